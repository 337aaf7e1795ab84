"""The import graph between the packages has no back arrows (README, "Dependency direction").

- ``host_sdk`` never imports ``sim_hil``: it names the emulator's parts as text in its
  by-name tables (``host_sdk.extensions.EMULATOR_PARTS``, ``host_sdk.transport``'s
  providers) and imports them on first use.
- ``sim_hil`` imports ``host_sdk`` only in the modules that extend the SDK (the ``sim``
  transport, the emulated rigs and the lockstep scripts, which drive the robot through the
  SDK's client), and those are the modules the SDK's tables name; and in the Gym
  environment, which drives it through the client too.
- ``protocol`` and ``firmware_py`` import neither.
"""
import ast
import os
import subprocess
import sys

import pytest

from host_sdk import extensions
from host_sdk import transport as tr

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# sim_hil's SDK extensions, and the host_sdk modules (interfaces) each may import
SIM_EXTENSIONS = {
    "sim_hil.sdk_port": {"host_sdk.errors", "host_sdk.transport", "host_sdk.client"},
    "sim_hil.rigs": {"host_sdk.characterize", "host_sdk.client", "host_sdk.commands"},
    "sim_hil.scripts": {"host_sdk.commands", "host_sdk.errors"},
}
# sim_hil modules that drive the emulator through the SDK's client without the SDK naming
# them (an entry point of their own)
SIM_SDK_USERS = {
    "sim_hil.gym_env": {"host_sdk.commands", "host_sdk.errors"},
}


def _modules(package):
    """(dotted module name, path) of every .py file under ``package``."""
    out = []
    for dirpath, dirnames, filenames in os.walk(os.path.join(ROOT, package)):
        dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
        for fn in sorted(filenames):
            if fn.endswith(".py"):
                path = os.path.join(dirpath, fn)
                rel = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
                out.append((rel[:-len(".__init__")] if rel.endswith(".__init__") else rel,
                            path))
    return out


def imported_modules(source, module_name, is_package=False):
    """Every module ``source`` imports (absolute dotted names, relative imports resolved;
    ``from P import x`` counts as ``P.x``), including ``importlib.import_module("x")`` and
    ``__import__("x")`` with literal text."""
    tree = ast.parse(source)
    parts = module_name.split(".")
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = parts if is_package else parts[:-1]
                base = base[:len(base) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module
            # "from P import x" imports P.x (a submodule, or a name of P's namespace)
            out.update(name + "." + a.name for a in node.names)
        elif isinstance(node, ast.Call) and node.args:
            f = node.func
            fname = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", None)
            arg = node.args[0]
            if fname in ("import_module", "__import__") and isinstance(arg, ast.Constant) \
                    and isinstance(arg.value, str):
                out.add(arg.value)
    return out


def _in_package(name, package):
    return name == package or name.startswith(package + ".")


def _imports_of(package, target):
    """{module: sorted imported names of ``target``} for the modules of ``package``."""
    found = {}
    for mod, path in _modules(package):
        with open(path) as f:
            src = f.read()
        names = imported_modules(src, mod, path.endswith("__init__.py"))
        hits = sorted(n for n in names if _in_package(n, target))
        if hits:
            found[mod] = hits
    return found


def test_the_checker_sees_every_import_form():
    src = ("import sim_hil\nimport os, sim_hil.runner as r\nfrom sim_hil import physics\n"
           "def f():\n    from sim_hil.plant import Plant\n"
           "    importlib.import_module('sim_hil.rigs')\n    __import__('sim_hil.x')\n"
           "from . import sibling\nfrom ..b import c\n"
           "TABLE = {'a': 'sim_hil.rigs:SimDyno'}\n")
    names = imported_modules(src, "pkg.sub.mod")
    assert {"sim_hil", "sim_hil.runner", "sim_hil.physics", "sim_hil.plant.Plant",
            "sim_hil.rigs", "sim_hil.x", "pkg.sub.sibling", "pkg.b.c"} <= names
    # text in a table is not an import
    assert "sim_hil.rigs:SimDyno" not in names
    assert imported_modules("from . import x\n", "pkg", is_package=True) == {"pkg.x"}


def test_host_sdk_never_imports_sim_hil():
    assert _imports_of("host_sdk", "sim_hil") == {}


def test_sim_hil_imports_host_sdk_only_in_its_sdk_extensions():
    found = _imports_of("sim_hil", "host_sdk")
    allowed_by_module = dict(SIM_EXTENSIONS, **SIM_SDK_USERS)
    assert set(found) <= set(allowed_by_module), found
    for mod, names in found.items():
        allowed = allowed_by_module[mod]
        bad = [n for n in names
               if not any(n == a or n.startswith(a + ".") for a in allowed)]
        assert not bad, "%s imports %s (allowed: %s)" % (mod, bad, sorted(allowed))


def test_the_extensions_are_what_the_sdk_names():
    named = {t.partition(":")[0] for t in extensions.EMULATOR_PARTS.values()}
    named |= set(tr._PROVIDERS.values())
    assert set(SIM_EXTENSIONS) <= named
    assert all(_in_package(m, "sim_hil") for m in named)


@pytest.mark.parametrize("package", ["protocol", "firmware_py"])
def test_the_core_packages_import_neither_sdk_nor_emulator(package):
    assert _imports_of(package, "host_sdk") == {}
    assert _imports_of(package, "sim_hil") == {}


def test_every_registered_part_loads():
    for name, target in extensions.EMULATOR_PARTS.items():
        obj = extensions.load(name)
        mod, _, attr = target.partition(":")
        assert obj is getattr(sys.modules[mod], attr)


def test_unknown_or_missing_parts_say_which(monkeypatch):
    with pytest.raises(extensions.ExtensionMissing, match="unknown emulator part 'nope'"):
        extensions.load("nope")
    monkeypatch.setitem(extensions.EMULATOR_PARTS, "ghost", "no_such_package_xyz.rigs:X")
    with pytest.raises(extensions.ExtensionMissing,
                       match="needs the module no_such_package_xyz.rigs.*emulator package"):
        extensions.load("ghost")
    monkeypatch.setitem(extensions.EMULATOR_PARTS, "ghost2", "sim_hil.rigs:NoSuchRig")
    with pytest.raises(extensions.ExtensionMissing, match="has no 'NoSuchRig'"):
        extensions.load("ghost2")


def test_importing_the_sdk_and_its_cli_loads_no_emulator():
    code = ("import sys\n"
            "import host_sdk, host_sdk.locomotion, host_sdk.characterize, host_sdk.urdf\n"
            "import host_sdk.paper_benchmarks.scramble, host_sdk.cli, host_sdk.extensions\n"
            "from host_sdk.cli_cmds import sim, bench, characterize, demo, trot, urdf\n"
            "host_sdk.cli.build_parser()\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'sim_hil'))\n")
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
