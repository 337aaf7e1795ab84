"""MicroPython images with the firmware frozen in: the Teensy 4.1 image and the qemu Cortex-M7.

Builds (or reuses, keyed by their inputs) both images from the MicroPython bundle
($PUPPER_MICROPYTHON_SRC, default ../shared/micropython/micropython-src.tar.gz beside the
repository) once per session, into build/firmware/TARGET (the CLI's default output);
checks what the Teensy image holds (machine.CAN, the frozen firmware and nothing else of
ours), that builds are reproducible, and runs every portable test module inside the
emulated Cortex-M7 (ports/qemu BOARD=MPS2_AN500, 768 KiB heap). Without the ARM toolchain,
qemu-system-arm or the bundle the image tests skip, except in CI (CI=true or
PUPPER_REQUIRE_QEMU=1), where they fail.
"""
import glob
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys

import pytest

import firmware_py
from host_sdk import cli, firmware_image, mpbuild
from protocol import schema

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PORTABLE = sorted(glob.glob(os.path.join(ROOT, "tests", "portable", "test_*.py")))
GOLDEN = os.path.join(ROOT, "tests", "vectors", "protocol_golden.json")
REQUIRED = (os.environ.get("CI", "").lower() == "true"
            or os.environ.get("PUPPER_REQUIRE_QEMU") == "1")


def _unavailable(reason):
    if REQUIRED:
        pytest.fail("%s (required here: CI=true or PUPPER_REQUIRE_QEMU=1)" % reason)
    pytest.skip(reason)


def _bundle():
    src = mpbuild.default_bundle(ROOT)
    if not os.path.exists(src):
        _unavailable("MicroPython source bundle %s is missing" % src)
    return src


def _toolchain():
    for tool in ("arm-none-eabi-gcc", "arm-none-eabi-objcopy", "make"):
        if shutil.which(tool) is None:
            _unavailable("%s not found (apt-get install gcc-arm-none-eabi "
                         "libnewlib-arm-none-eabi)" % tool)


def _image_dir(target):
    """The CLI's default output (``.ci/run`` builds there first), reused when its inputs
    match."""
    return os.path.join(ROOT, "build", "firmware", target)


@pytest.fixture(scope="session")
def teensy_image():
    _toolchain()
    info = mpbuild.ensure_image("micropython-teensy41-image", _bundle(),
                                _image_dir("micropython-teensy41-image"), source_root=ROOT)
    return _image_dir("micropython-teensy41-image"), info


def _qemu():
    _toolchain()
    if shutil.which("qemu-system-arm") is None:
        _unavailable("qemu-system-arm not found (apt-get install qemu-system-arm)")


@pytest.fixture(scope="session")
def qemu_image():
    """The image the benchmark measures (768 KiB heap, like the Teensy's)."""
    _qemu()
    info = mpbuild.ensure_image("qemu-m7-image", _bundle(), _image_dir("qemu-m7-image"),
                                source_root=ROOT)
    return _image_dir("qemu-m7-image"), info


# Some portable tests collect a whole run's host output or byte stream in one buffer
# (up to ~500 KB while it grows by reallocation), more than the 768 KiB heap holds next to the
# firmware once fragmented; the tests run on the same image with a 3 MiB heap (the
# unix-port runs use 4 MB; the emulated board has 4 MiB of RAM in all).
TEST_HEAP_BYTES = 3 * 1024 * 1024


@pytest.fixture(scope="session")
def qemu_test_image():
    _qemu()
    out = _image_dir("qemu-m7-image") + "-testheap"
    info = mpbuild.ensure_image("qemu-m7-image", _bundle(), out, source_root=ROOT,
                                extra_make_vars=["MICROPY_HEAP_SIZE=%d" % TEST_HEAP_BYTES])
    return out, info


def _sha(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def _expected_firmware_files():
    """firmware_py + protocol files a Teensy image must freeze, derived independently of
    the builder: every .py except CPython-only ones (a '# pupper-targets:' line without
    micropython-teensy4/all, protocol/host.py, protocol/docs.py) and other boards' modules."""
    out = set()
    for pkg in ("firmware_py", "protocol"):
        for p in glob.glob(os.path.join(ROOT, pkg, "**", "*.py"), recursive=True):
            rel = os.path.relpath(p, ROOT).replace(os.sep, "/")
            if rel in ("protocol/host.py", "protocol/docs.py"):
                continue
            with open(p, encoding="utf-8") as f:
                head = [f.readline() for _ in range(15)]
            marks = [ln for ln in head if ln.strip().startswith("# pupper-targets:")]
            if marks and not re.search(r"\b(micropython-teensy4|all)\b", marks[0]):
                continue
            base = rel.split("/")[-1]
            if "/boards/" in rel and not marks and ("unix" in base or "circuitpython" in base):
                continue
            out.add(rel)
    return out


def _frozen_names(data):
    """Frozen module paths named in an image's bytes (the frozen-names table)."""
    return set(m.decode() for m in re.findall(rb"(?<=\x00)[A-Za-z_][\w/]*\.py(?=\x00)", data))


# ---- no toolchain needed ----

def test_the_pinned_commit_is_checked(tmp_path):
    top = tmp_path / "mp"
    for rel in ("py/mpconfig.h", "mpy-cross/Makefile", "tools/makemanifest.py"):
        (top / rel).parent.mkdir(parents=True, exist_ok=True)
        (top / rel).write_text("")
    other = "0123456789abcdef0123456789abcdef01234567"
    (top / "BUNDLE_INFO.txt").write_text("bundle\nmicropython         %s (v1.30)\n" % other)
    src = mpbuild.open_source(str(top), cache_dir=str(tmp_path / "cache"))
    assert src.commit == other
    with pytest.raises(mpbuild.MicroPythonBuildError) as e:
        mpbuild.check_commit(src)
    msg = str(e.value)
    assert other in msg and mpbuild.PINNED_MICROPYTHON_COMMIT in msg
    assert "--allow-micropython-commit" in msg
    mpbuild.check_commit(src, allow_commit=other[:10])          # explicit override
    with pytest.raises(mpbuild.MicroPythonBuildError, match="does not match"):
        mpbuild.check_commit(src, allow_commit="fedcba9876")
    (top / "BUNDLE_INFO.txt").write_text(
        "micropython         %s (v1.29.0-preview-716)\n" % mpbuild.PINNED_MICROPYTHON_COMMIT)
    mpbuild.check_commit(mpbuild.open_source(str(top), cache_dir=str(tmp_path / "cache")))


def test_a_source_that_is_not_micropython_is_refused(tmp_path, capsys):
    with pytest.raises(mpbuild.MicroPythonBuildError, match="not a MicroPython source tree"):
        mpbuild.open_source(str(tmp_path), cache_dir=str(tmp_path / "c"))
    with pytest.raises(mpbuild.MicroPythonBuildError, match="does not exist"):
        mpbuild.open_source(str(tmp_path / "nope.tar.gz"), cache_dir=str(tmp_path / "c"))
    rc = cli.main(["firmware", "build", "--target", "qemu-m7-image", "-o", str(tmp_path / "o")])
    assert rc == 1
    assert "--micropython SRC" in capsys.readouterr().err


def test_frozen_selection_is_the_slot_image_selection():
    teensy = mpbuild.frozen_files("micropython-teensy41-image", ROOT)
    paths = set(rel for rel, _, _ in teensy)
    firmware = set(p for p in paths if p.startswith(("firmware_py/", "protocol/")))
    assert firmware == _expected_firmware_files()
    assert "firmware_py/boards/micropython_teensy41.py" in paths
    assert paths - firmware == {"main.py"}                 # the frozen boot, nothing else
    qemu = set(rel for rel, _, _ in mpbuild.frozen_files("qemu-m7-image", ROOT))
    assert qemu - firmware == ({"_mp_firmware_bench.py", "mp_run.py"}
                               | set(os.path.basename(p) for p in
                                     glob.glob(os.path.join(ROOT, "tests", "portable", "*.py"))))


# The frozen main.py under each interpreter: what it starts in each filesystem state.
_FAKE_FIRMWARE = "def run():\n    print('FROZEN-FIRMWARE-RUN')\n"


def _interpreters():
    out = [sys.executable]
    mp = shutil.which("micropython")
    if mp:
        out.append(mp)
    return out


@pytest.mark.parametrize("exe", _interpreters(), ids=lambda p: os.path.basename(p))
@pytest.mark.parametrize("case", ["empty", "own_main", "loader_no_slot", "noboot"])
def test_frozen_main_defers_to_the_filesystem(tmp_path, exe, case):
    fake = tmp_path / "frozen" / "firmware_py"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("")
    (fake / "main.py").write_text(_FAKE_FIRMWARE)
    board = tmp_path / "board"
    board.mkdir()
    (tmp_path / "frozen_main.py").write_text(mpbuild.FROZEN_MAIN_SOURCE)
    if case == "own_main":
        (board / "main.py").write_text("print('USER-MAIN')\n")
    if case == "loader_no_slot":
        (board / "main.py").write_text(firmware_image.LOADER_SOURCE)
    if case == "noboot":
        (board / "pupper").mkdir()
        (board / "pupper" / "noboot").write_text("")
        (board / "main.py").write_text(firmware_image.LOADER_SOURCE)
    runner = ("import sys\nsys.path.insert(0, %r)\nexec(open(%r).read(), {'__name__': "
              "'__main__'})\n" % (str(tmp_path / "frozen"), str(tmp_path / "frozen_main.py")))
    p = subprocess.run([exe, "-c", runner], cwd=str(board), capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stdout + p.stderr
    out = p.stdout
    if case == "empty":
        assert "FROZEN-FIRMWARE-RUN" in out
    elif case == "own_main":
        assert "USER-MAIN" in out and "FROZEN-FIRMWARE-RUN" not in out
    elif case == "loader_no_slot":
        assert "no bootable firmware slot" in out and "FROZEN-FIRMWARE-RUN" in out
    else:
        assert "staying in the REPL" in out and "FROZEN-FIRMWARE-RUN" not in out
        assert "no bootable" not in out


def test_frozen_main_runs_a_flashed_slot_before_the_frozen_copy(tmp_path):
    """A slot image flashed with `pupper flash` (loader + pupper/slot_a) wins over the
    frozen firmware: the loader imports the slot's modules and calls its entry."""
    fake = tmp_path / "frozen" / "firmware_py"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("FIRMWARE_VERSION = 'frozen'\n")
    (fake / "main.py").write_text(_FAKE_FIRMWARE)
    board = tmp_path / "board"
    slot = board / "pupper" / "slot_a"
    (slot / "firmware_py").mkdir(parents=True)
    (slot / "protocol").mkdir(parents=True)
    (slot / "firmware_py" / "__init__.py").write_text("FIRMWARE_VERSION = '9.9.9'\n")
    (slot / "firmware_py" / "main.py").write_text("def run():\n    print('SLOT-RUN')\n")
    (slot / "protocol" / "__init__.py").write_text("")
    (slot / "protocol" / "schema.py").write_text("def schema_hash():\n    return 7\n")
    (slot / "manifest.json").write_text(json.dumps({
        "firmware_version": "9.9.9", "schema_hash": 7, "git_revision": "x",
        "entry": {"module": "firmware_py.main", "function": "run"},
        "files": {"firmware_py/__init__.py": {}, "protocol/schema.py": {}}}))
    (board / "pupper" / "active").write_text("slot_a")
    (board / "main.py").write_text(firmware_image.LOADER_SOURCE)
    (tmp_path / "frozen_main.py").write_text(mpbuild.FROZEN_MAIN_SOURCE)
    runner = ("import sys\nsys.path.insert(0, %r)\nexec(open(%r).read(), {'__name__': "
              "'__main__'})\n" % (str(tmp_path / "frozen"), str(tmp_path / "frozen_main.py")))
    p = subprocess.run([sys.executable, "-c", runner], cwd=str(board), capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "SLOT-RUN" in p.stdout and "FROZEN-FIRMWARE-RUN" not in p.stdout


# ---- the images ----

def test_teensy_image_holds_machine_can_and_the_frozen_firmware(teensy_image):
    out, info = teensy_image
    for name in ("firmware.hex", "firmware.bin", "firmware.elf", "SHA256SUMS", "build-info.json"):
        assert os.path.isfile(os.path.join(out, name)), name
    nm = subprocess.run(["arm-none-eabi-nm", os.path.join(out, "firmware.elf")],
                        capture_output=True, text=True, timeout=60).stdout
    symbols = set(line.split()[-1] for line in nm.splitlines() if line.strip())
    assert "machine_can_type" in symbols
    assert {"machine_can_send", "machine_can_recv"} <= symbols
    assert "pupper_kernels_module" in symbols            # the C kernels are compiled in
    with open(os.path.join(out, "firmware.bin"), "rb") as f:
        data = f.read()
    names = _frozen_names(data)
    ours = set(n for n in names if n.startswith(("firmware_py/", "protocol/")))
    assert ours == _expected_firmware_files()
    assert "main.py" in names and "_boot.py" in names        # our boot + the port's fs mount
    assert not any(n.startswith(("test_", "_mp_firmware")) for n in names)
    # the hex is the same image as the bin (objcopy of one ELF): first data record
    with open(os.path.join(out, "firmware.hex")) as f:
        hex_text = f.read()
    assert hex_text.startswith(":") and hex_text.rstrip().endswith(":00000001FF")


def test_build_info_and_sums_describe_the_image(teensy_image):
    out, info = teensy_image
    with open(os.path.join(out, "build-info.json")) as f:
        assert json.load(f) == info
    assert info["micropython"]["commit"] == mpbuild.PINNED_MICROPYTHON_COMMIT
    assert info["firmware_version"] == firmware_py.FIRMWARE_VERSION
    assert info["schema_hash"] == schema.schema_hash()
    assert "MICROPY_PY_SSL=0" in info["make_options"]
    assert "MICROPY_SSL_MBEDTLS=0" in info["make_options"]
    assert "USER_C_MODULES=firmware_native" in info["make_options"]
    native = {f["path"]: f["sha256"] for f in info["native_modules"]}
    c_source = "firmware_native/pupper_kernels/pupper_kernels.c"
    assert native[c_source] == _sha(os.path.join(ROOT, *c_source.split("/")))
    rev = subprocess.run(["git", "-C", ROOT, "rev-parse", "HEAD"], capture_output=True,
                         text=True).stdout.strip()
    assert info["git_revision"] == rev
    with open(os.path.join(out, "SHA256SUMS")) as f:
        sums = dict(reversed(line.split()) for line in f if line.strip())
    assert set(sums) == {"firmware.hex", "firmware.bin", "firmware.elf"}
    for name, digest in sums.items():
        assert _sha(os.path.join(out, name)) == digest == info["files"][name]["sha256"]
    frozen = {f["path"]: f["sha256"] for f in info["frozen"]}
    assert frozen["firmware_py/core.py"] == _sha(os.path.join(ROOT, "firmware_py", "core.py"))


def test_qemu_image_is_reproducible(qemu_image, tmp_path, capsys):
    """The CLI builds the same bytes into another directory; `show` verifies them."""
    out, info = qemu_image
    rc = cli.main(["firmware", "build", "--target", "qemu-m7-image", "--micropython",
                   _bundle(), "-o", str(tmp_path / "again"), "--source", ROOT])
    assert rc == 0
    with open(os.path.join(tmp_path, "again", "build-info.json")) as f:
        again = json.load(f)
    assert again["input_key"] == info["input_key"]
    assert cli.main(["firmware", "show", str(tmp_path / "again")]) == 0
    assert "all files match build-info.json" in capsys.readouterr().out
    with open(os.path.join(tmp_path, "again", "firmware.bin"), "r+b") as f:
        f.seek(4096)
        b = f.read(1)
        f.seek(4096)
        f.write(bytes([b[0] ^ 1]))
    assert cli.main(["firmware", "show", str(tmp_path / "again")]) == 1
    assert "does not match" in capsys.readouterr().err
    assert again["files"] == info["files"]      # every output byte-identical (sha256)
    with open(os.path.join(out, "build-info.json")) as a:
        assert json.load(a) == again


def test_qemu_image_runs_the_c_kernels(qemu_image):
    """The image the benchmark measures picks the C kernels, so test_fw_kernels.py runs its
    comparisons with them there (instead of skipping)."""
    out, info = qemu_image
    assert "USER_C_MODULES=firmware_native" in info["make_options"]
    with mpbuild.QemuBoard(out, icount=False, timeout_s=120) as board:
        text = board.exec("import firmware_py.kernels as k\n"
                          "print('NATIVE', k.NATIVE, k.joint_pd is k.native.joint_pd)\n")
    assert "NATIVE True True" in text, text


_STDIN_SCRIPT = """import select, sys
import firmware_py.kernels as k
read_into = k.stdin_read_into
print('PICKED', read_into is k.native.stdin_read_into)
buf = bytearray(64)
buf[0] = 0xAA
print('EMPTY', read_into(buf, 512), buf[0])       # nothing sent: must return, not wait
poller = select.poll()
poller.register(sys.stdin, select.POLLIN)
print('READY')
while not poller.poll(0):
    pass
print('CAP0', read_into(buf, 0))                  # a byte waits: max_n 0 takes nothing
got = bytearray()
sizes = []
limits = (3, 512)                                 # max_n, then len(buf) is the cap
for i in range(200000):
    n = read_into(buf, limits[len(sizes) & 1])
    if n:
        sizes.append(n)
        got.extend(buf[0:n])
        if len(got) >= 256:
            break
print('GOT', bytes(got).hex(), 'CALLS', len(sizes), 'MAX3', max(sizes[0::2]),
      'MAX64', max(sizes[1::2]))
print('AFTER', read_into(buf, 512))
"""


def test_qemu_stdin_read_into_takes_the_waiting_bytes_without_waiting(qemu_image):
    """pupper_kernels.stdin_read_into on the board's stdin (the qemu board's UART): 0 and
    no wait when nothing is there, every byte value (0x03 and CR included: no Ctrl-C or
    newline handling) in order, at most max_n and len(buf) per call. How many bytes one
    call gets is not asserted: the emulated UART holds one byte, and whether qemu hands
    over the next one while the call runs depends on the host's scheduling."""
    out, _ = qemu_image
    with mpbuild.QemuBoard(out, icount=True, timeout_s=120) as board:
        board._write(_STDIN_SCRIPT.encode() + b"\x04")
        board._read_until(b"OK", 30.0, "the raw REPL's OK")
        head = board._read_until(b"READY", 60.0, "READY").decode()
        board._write(bytes(range(256)))
        text = board._read_until(b"\x04", 120.0, "the script's output").decode()
        err = board._read_until(b"\x04>", 30.0, "the script's errors").decode()
    assert err[:-2].strip() == "", err
    assert "PICKED True" in head and "EMPTY 0 170" in head, head
    assert "CAP0 0" in text, text
    m = re.search(r"GOT ([0-9a-f]+) CALLS (\d+) MAX3 (\d+) MAX64 (\d+)", text)
    assert m is not None, text
    assert bytes.fromhex(m.group(1)) == bytes(range(256))
    assert int(m.group(3)) <= 3 and int(m.group(4)) <= 64
    assert 1 <= int(m.group(2)) <= 256
    assert "AFTER 0" in text, text


# ---- the portable tests on the emulated Cortex-M7 ----

# A littlefs filesystem in RAM mounted at / (the tests' /tmp and the golden vectors).
_SETUP = """import vfs, os, gc
class _RamDisk:
    def __init__(self, blocks, size):
        self.size = size
        self.data = bytearray(blocks * size)
    def readblocks(self, n, buf, off=0):
        a = n * self.size + off
        buf[:] = self.data[a:a + len(buf)]
    def writeblocks(self, n, buf, off=None):
        a = n * self.size + (off or 0)
        self.data[a:a + len(buf)] = buf
    def ioctl(self, op, arg):
        if op == 4:
            return len(self.data) // self.size
        if op == 5:
            return self.size
        if op == 6:
            return 0
_d = _RamDisk(160, 512)
vfs.VfsLfs2.mkfs(_d)
vfs.mount(vfs.VfsLfs2(_d), "/")
os.chdir("/")
for _p in ("/tmp", "/tests", "/tests/vectors"):
    os.mkdir(_p)
_f = open("/tests/vectors/protocol_golden.json", "wb")
"""


def _golden_chunks():
    with open(GOLDEN, "rb") as f:
        data = f.read()
    return ["_f.write(%r)\n" % data[i:i + 2048] for i in range(0, len(data), 2048)]


def _needs_files(module):
    with open(module, encoding="utf-8") as f:
        text = f.read()
    return "open(" in text or "/tmp" in text


# Tests that pin bit-exact float64 results of the unix port / CPython (glibc's libm): the
# qemu port's libm (lib/libm_dbl) differs in the last bits of some results (first
# divergence: a float of record 247 of _fw_equiv seed 1, 2 ulp). Each listed test must
# fail here (so the list stays current), every other one must pass.
LIBM_DEPENDENT = {
    "test_fw_equiv.py": {"test_scripted_scenarios_produce_the_pinned_outputs",
                         "test_buses_with_recv_into_give_the_same_outputs"},
}


@pytest.mark.parametrize("module", PORTABLE, ids=[os.path.basename(m) for m in PORTABLE])
def test_portable_module_on_qemu_m7(qemu_test_image, module):
    out, info = qemu_test_image
    name = os.path.basename(module)
    with mpbuild.QemuBoard(out, icount=False, timeout_s=600) as board:
        if _needs_files(module):        # the RAM disk costs heap: only where files are used
            board.exec(_SETUP)
            for chunk in _golden_chunks():
                board.exec(chunk)
            board.exec("_f.close()\ndel _f, _d\n")
        board.exec("import gc\ngc.collect()\n")
        text = board.exec("import mp_run\nmp_run.main(['mp_run', '', %r])\n" % name)
    m = re.search(r"^(\d+) passed, (\d+) failed\s*$", text, re.M)
    assert m is not None, "no summary from the qemu board:\n" + text
    failed = set(re.findall(r"^FAIL %s::(\w+):" % re.escape(name), text, re.M))
    assert failed == LIBM_DEPENDENT.get(name, set()), text
    assert int(m.group(2)) == len(failed), text
    assert int(m.group(1)) > 0, text
