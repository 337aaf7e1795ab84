"""The C610 CAN database (``host_sdk/data/c610.dbc``) for the standard CAN tools.

The DBC describes the DJI C610 frames as the firmware speaks them (``firmware_py.c610``):
command frames 0x200 (ESC ids 1-4) and 0x1FF (ids 5-8) with four big-endian int16 current
set-points in mA, and feedback frames 0x201-0x208 with the rotor angle (0..8191 counts per
rotor turn), rotor speed (rpm) and measured current (mA). Open it in SavvyCAN, python-can's
``can.viewer``, or cantools (``load()`` below; ``pip install "pupper[can]"``).
"""
import os

DBC_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "c610.dbc")


def load():
    """The database as a ``cantools.database.Database`` (cantools imported only here)."""
    import cantools
    return cantools.database.load_file(DBC_PATH)
