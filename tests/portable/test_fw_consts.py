"""The firmware modules keep their own const() copies of the protocol's mode, status and
error numbers (MicroPython folds a const() only inside its module, so the 1 kHz tick
compares against literals instead of looking names up); each copy must equal
protocol.schema's."""
from firmware_py import control, core, link, safety
from protocol import schema


def _same_as_schema(mod, prefix):
    names = [n for n in dir(mod) if n.startswith(prefix)]
    for name in names:
        assert getattr(mod, name) == getattr(schema, name), (prefix, name, getattr(mod, name))
    return sorted(names)


def test_mode_numbers():
    modes = ["MODE_CARTESIAN_IMPEDANCE", "MODE_DAMPING", "MODE_IDLE", "MODE_JOINT_PD",
             "MODE_TORQUE"]
    assert _same_as_schema(core, "MODE_") == modes
    assert _same_as_schema(safety, "MODE_") == modes
    assert _same_as_schema(control, "MODE_") == modes


def test_status_bits():
    names = _same_as_schema(safety, "STATUS_")
    assert len(names) == 15 and "STATUS_ARMED" in names and "STATUS_CAN_LOSS" in names
    assert safety.FAULT_BITS == sum(getattr(schema, n) for n in names) & ~(
        schema.STATUS_ARMED | schema.STATUS_ESTOP)


def test_error_codes():
    assert _same_as_schema(core, "ERR_") == ["ERR_BUSY", "ERR_OK", "ERR_OUT_OF_RANGE",
                                             "ERR_WRONG_STATE"]
    assert _same_as_schema(safety, "ERR_") == ["ERR_OK", "ERR_WRONG_STATE"]
    assert _same_as_schema(link, "ERR_") == ["ERR_MALFORMED", "ERR_NON_FINITE", "ERR_OK",
                                             "ERR_UNKNOWN_MESSAGE", "ERR_VERSION_MISMATCH"]
