"""An image's manifest cannot make `pupper flash` write outside the image's slot.

Crafted images (a valid image whose manifest was edited, with the named files put where the
edited manifest says, so that every hash still checks out) are flashed onto the virtual
board (the MicroPython unix port behind a pty, see _flash_board.py) and onto a CircuitPython
drive. Each must be refused with an UnsafeManifestError (a FlashError) naming the manifest
field and value, before anything is written: the board's files are byte-identical afterwards,
the calibration ``pupper/config.bin`` included.
"""
import hashlib
import json
import os
import re
import shutil
import sys

import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _flash_board import MICROPYTHON, TEST_ENTRY, VirtualBoard  # noqa: E402

from host_sdk import cli, firmware_image, flash  # noqa: E402
from host_sdk.errors import FlashError  # noqa: E402

ENTRY = "pupper_flash_entry:run"
CONFIG = b"PUPPER-CALIBRATION\x00\x01\x02" * 8


def _tree(root):
    """{relative path: bytes} of every file under ``root`` (directories as b'<dir>')."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for d in dirnames:
            out[os.path.relpath(os.path.join(dirpath, d), root) + "/"] = b"<dir>"
        for fn in filenames:
            p = os.path.join(dirpath, fn)
            with open(p, "rb") as f:
                out[os.path.relpath(p, root)] = f.read()
    return out


def _craft(src, dst, loader_path=None, file_path=None):
    """A copy of image ``src`` at ``dst`` whose manifest names ``loader_path`` as the loader
    and/or adds ``file_path`` to its files; the bytes are put where the edited manifest
    points (relative to ``dst``, or absolute), so only the path rules can refuse it."""
    shutil.copytree(src, dst)
    with open(os.path.join(dst, "manifest.json")) as f:
        manifest = json.load(f)
    if loader_path is not None:
        old = os.path.join(dst, manifest["loader"]["path"])
        new = os.path.join(dst, *loader_path.split("/")) if not loader_path.startswith("/") \
            else loader_path
        os.makedirs(os.path.dirname(new), exist_ok=True)
        os.replace(old, new)
        manifest["loader"]["path"] = loader_path
    if file_path is not None:
        data = b"written outside the slot\n"
        p = file_path if file_path.startswith("/") else os.path.join(dst, *file_path.split("/"))
        os.makedirs(os.path.dirname(os.path.abspath(p)), exist_ok=True)
        with open(p, "wb") as f:
            f.write(data)
        manifest["files"][file_path] = {"sha256": hashlib.sha256(data).hexdigest(),
                                        "size": len(data)}
    with open(os.path.join(dst, "manifest.json"), "w") as f:
        f.write(firmware_image.manifest_text(manifest))
    return dst


@pytest.fixture(scope="module")
def unix_image(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("images") / "unix")
    firmware_image.build_image(out, "unix", entry=ENTRY, extra_modules=TEST_ENTRY)
    return out


# Loader paths that name something other than the board's one boot file.
BAD_LOADER_PATHS = [
    "pupper/config.bin",                # the calibration
    "pupper/active",                    # the slot pointer
    "pupper/slot_b/manifest.json",      # the other slot
    "pupper/slot_a/firmware_py/core.mpy",
    "../main.py",                       # above the board's root
    "pupper/../main.py",                # ".." inside a path that ends where main.py is
    "boot.py",                          # another file MicroPython runs at boot
    "Main.py",                          # the same file on a FAT drive, but not the name
]

# File paths that would leave the slot directory (or are not plain names).
BAD_FILE_PATHS = [
    "../config.bin",
    "../slot_b/manifest.json",
    "firmware_py/../../../main.py",
    "./firmware_py/x.mpy",
    "firmware_py//x.mpy",
    "firmware_py\\x.mpy",
    ".hidden.mpy",
    "manifest.json",
]


@pytest.mark.parametrize("loader_path", BAD_LOADER_PATHS)
def test_loader_path_other_than_the_boot_file_is_refused(unix_image, tmp_path, loader_path):
    bad = _craft(unix_image, str(tmp_path / "img" / "bad"), loader_path=loader_path)
    with pytest.raises(flash.UnsafeManifestError) as e:
        firmware_image.verify_image(bad)
    assert (e.value.field, e.value.value) == ("loader.path", loader_path)
    assert "loader.path = %r" % loader_path in str(e.value) and "'main.py'" in str(e.value)
    assert isinstance(e.value, FlashError) and isinstance(e.value, firmware_image.ImageError)


@pytest.mark.parametrize("file_path", BAD_FILE_PATHS)
def test_file_path_outside_the_slot_is_refused(unix_image, tmp_path, file_path):
    bad = _craft(unix_image, str(tmp_path / "img" / "bad"), file_path=file_path)
    with pytest.raises(flash.UnsafeManifestError) as e:
        firmware_image.load_manifest(bad)
    assert (e.value.field, e.value.value) == ("files[%r]" % file_path, file_path)
    assert "files[%r]" % file_path in str(e.value)


def test_absolute_paths_are_refused(unix_image, tmp_path):
    target = str(tmp_path / "elsewhere" / "main.py")
    bad = _craft(unix_image, str(tmp_path / "img1"), loader_path=target)
    with pytest.raises(flash.UnsafeManifestError, match="loader.path = %r" % target):
        firmware_image.verify_image(bad)
    target = str(tmp_path / "elsewhere" / "config.bin")
    bad = _craft(unix_image, str(tmp_path / "img2"), file_path=target)
    with pytest.raises(flash.UnsafeManifestError, match="absolute path") as e:
        firmware_image.verify_image(bad)
    assert (e.value.field, e.value.value) == ("files[%r]" % target, target)


def test_other_manifest_fields_are_checked(unix_image):
    manifest = firmware_image.load_manifest(unix_image)
    cases = [
        ("target", "teensy3", "target"),
        ("loader", "main.py", "loader"),
        ("files", ["a.mpy"], "files"),
        ("entry", {"module": "os; import x", "function": "run"}, "entry.module"),
        ("entry", {"module": "m", "function": "run()"}, "entry.function"),
    ]
    for key, value, field in cases:
        m = json.loads(json.dumps(manifest))
        m[key] = value
        with pytest.raises(flash.UnsafeManifestError) as e:
            firmware_image.check_manifest_paths(m)
        assert e.value.field == field, (key, value)
    m = json.loads(json.dumps(manifest))
    m["files"]["protocol/wire.mpy"]["sha256"] = "../x"
    with pytest.raises(flash.UnsafeManifestError, match=r"files\['protocol/wire.mpy'\].sha256"):
        firmware_image.check_manifest_paths(m)
    m = json.loads(json.dumps(manifest))
    m["files"]["protocol/wire.mpy"]["size"] = -1
    with pytest.raises(flash.UnsafeManifestError, match=r"files\['protocol/wire.mpy'\].size"):
        firmware_image.check_manifest_paths(m)
    # The real image passes, and a CircuitPython manifest's loader is code.py, not main.py.
    firmware_image.check_manifest_paths(manifest)
    m = json.loads(json.dumps(manifest))
    m["target"] = "circuitpython"
    with pytest.raises(flash.UnsafeManifestError, match="always 'code.py'"):
        firmware_image.check_manifest_paths(m)
    m["loader"]["path"] = "code.py"
    firmware_image.check_manifest_paths(m)


@pytest.mark.skipif(MICROPYTHON is None, reason="micropython not installed")
def test_crafted_images_leave_the_board_byte_identical(unix_image, tmp_path, capsys):
    root = str(tmp_path / "board")
    os.makedirs(os.path.join(root, "pupper"))
    with open(os.path.join(root, "pupper", "config.bin"), "wb") as f:
        f.write(CONFIG)
    board = VirtualBoard(root)
    outside = str(tmp_path / "outside")   # an absolute path beside the board's root
    os.makedirs(outside)
    try:
        flash.flash(port=board.port, image=unix_image, reset="none", backup_dir=None)
        before = _tree(root)
        assert before["pupper/config.bin"] == CONFIG and before["pupper/active"] == b"slot_a\n"
        crafted = [("loader.path", p, _craft(unix_image, str(tmp_path / ("l%d" % n) / "i"),
                                             loader_path=p))
                   for n, p in enumerate(BAD_LOADER_PATHS)]
        absolute = os.path.join(outside, "main.py")
        crafted.append(("loader.path", absolute,
                        _craft(unix_image, str(tmp_path / "abs"), loader_path=absolute)))
        file_paths = ["../config.bin", "../slot_a/manifest.json", os.path.join(outside, "cfg")]
        crafted += [("files[%r]" % p, p, _craft(unix_image, str(tmp_path / ("f%d" % n) / "i"),
                                                file_path=p))
                    for n, p in enumerate(file_paths)]
        outside_before = _tree(outside)
        for field, value, image in crafted:
            # Through flash() (refused before the port is opened) ...
            with pytest.raises(flash.UnsafeManifestError) as e:
                flash.flash(port=board.port, image=image, reset="none", backup_dir=None)
            assert (e.value.field, e.value.value) == (field, value)
            # ... and through flash_image() on a connected board (refused before writing).
            b = flash.open_board(port=board.port)
            try:
                with pytest.raises(flash.UnsafeManifestError, match=r"manifest field "):
                    flash.flash_image(b, image, reset="none", force=True)
            finally:
                b.close()
            assert _tree(root) == before, (field, value)
        # The command line says which field and value, and exits 1.
        bad = crafted[0][2]
        assert cli.main(["flash", "--port", board.port, "--image", bad, "--no-backup",
                         "--reset", "none"]) == 1
        err = capsys.readouterr().err
        assert "loader.path = 'pupper/config.bin'" in err
        assert _tree(root) == before
        assert _tree(outside) == outside_before
    finally:
        board.close()


def test_crafted_images_leave_a_circuitpython_drive_byte_identical(tmp_path):
    image = str(tmp_path / "cpy")
    firmware_image.build_image(image, "circuitpython", entry=ENTRY, extra_modules=TEST_ENTRY)
    drive = tmp_path / "CIRCUITPY"
    (drive / "pupper").mkdir(parents=True)
    (drive / "boot_out.txt").write_text("Adafruit CircuitPython 9.0.0 on 2024-03-19; test\n")
    (drive / "pupper" / "config.bin").write_bytes(CONFIG)
    flash.flash(drive=str(drive), image=image)
    before = _tree(str(drive))
    sibling = tmp_path / "sibling"
    sibling.mkdir()
    for n, path in enumerate(["pupper/config.bin", "main.py", "../sibling/code.py"]):
        bad = _craft(image, str(tmp_path / ("c%d" % n) / "img" / "x"), loader_path=path)
        with pytest.raises(flash.UnsafeManifestError,
                           match=r"loader\.path = %s.*'code\.py'" % re.escape(repr(path))):
            flash.flash(drive=str(drive), image=bad)
        assert _tree(str(drive)) == before
    assert list(sibling.iterdir()) == []
