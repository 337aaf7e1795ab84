"""Calibration backups that `pupper flash` keeps on the host are private to their owner.

The backup directory is 0700 and every backup file 0600, whatever the umask, also when the
directory (or older backups in it) already exist with looser modes.
"""
import hashlib
import os
import stat

import pytest

from host_sdk import flash

CONFIG = b"PUPPER-CALIBRATION\x00\x01\x02" * 8


class _Board:
    """The one board operation a backup needs: reading the config file."""

    def __init__(self, config):
        self.config = config

    def read(self, path):
        assert path == flash.CONFIG_PATH
        return self.config


def _mode(path):
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.fixture
def umask():
    """Set a umask for the test; the previous one comes back afterwards."""
    old = os.umask(0o022)
    os.umask(old)
    yield lambda mask: os.umask(mask)
    os.umask(old)


@pytest.mark.parametrize("mask", [0o000, 0o022, 0o002, 0o777])
def test_new_backup_dir_and_file_are_private_under_any_umask(tmp_path, umask, mask):
    umask(mask)
    backup_dir = str(tmp_path / "state" / "pupper" / "config-backups")
    path = flash.backup_config(_Board(CONFIG), backup_dir)
    umask(0o022)
    assert path == os.path.join(backup_dir, "config-%s.bin"
                                % hashlib.sha256(CONFIG).hexdigest()[:16])
    assert _mode(backup_dir) == 0o700
    assert _mode(path) == 0o600
    with open(path, "rb") as f:
        assert f.read() == CONFIG
    assert sorted(os.listdir(backup_dir)) == [os.path.basename(path)]  # no temp file left


def test_existing_loose_dir_and_old_backups_are_tightened(tmp_path, umask):
    umask(0o000)
    backup_dir = tmp_path / "config-backups"
    backup_dir.mkdir(mode=0o777)
    os.chmod(backup_dir, 0o755)
    old = backup_dir / "config-0123456789abcdef.bin"   # written by an earlier version
    old.write_bytes(b"older calibration")
    os.chmod(old, 0o644)
    same = backup_dir / ("config-%s.bin" % hashlib.sha256(CONFIG).hexdigest()[:16])
    same.write_bytes(CONFIG)                             # this config, backed up before
    os.chmod(same, 0o664)
    unrelated = backup_dir / "notes.txt"
    unrelated.write_text("not a backup")
    os.chmod(unrelated, 0o644)
    path = flash.backup_config(_Board(CONFIG), str(backup_dir))
    assert path == str(same)
    assert _mode(backup_dir) == 0o700
    assert _mode(old) == 0o600 and _mode(same) == 0o600
    assert _mode(unrelated) == 0o644  # not ours to change; unreadable to others via the dir
    assert old.read_bytes() == b"older calibration" and same.read_bytes() == CONFIG


def test_shared_sticky_dir_is_refused_and_left_alone(tmp_path):
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o1777)
    with pytest.raises(flash.FlashError, match="shared directory .*1777.*--backup-dir"):
        flash.backup_config(_Board(CONFIG), str(shared))
    assert _mode(shared) == 0o1777
    assert os.listdir(shared) == []


def test_no_config_on_the_board_writes_nothing(tmp_path):
    assert flash.backup_config(_Board(None), str(tmp_path / "b")) is None
    assert not (tmp_path / "b").exists()


def test_default_dir_follows_xdg_state_home(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xdg"))
    d = flash.default_backup_dir()
    assert d == str(tmp_path / "xdg" / "pupper" / "config-backups")
    path = flash.backup_config(_Board(CONFIG), d)
    assert _mode(d) == 0o700 and _mode(path) == 0o600
