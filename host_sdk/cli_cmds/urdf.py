"""``pupper urdf``: write the robot's URDF (generated from the one robot description)."""
import sys

NAME = "urdf"
HELP = "write Pupper's URDF, generated from firmware_py/robot.py (the emulator's numbers)"


def add_arguments(parser):
    parser.add_argument("-o", "--output", default=None, metavar="FILE.urdf",
                        help="file to write (default: stdout)")


def run(args):
    from host_sdk.urdf import robot_description, urdf_xml

    d = robot_description()
    text = urdf_xml(d)
    if args.output is None:
        sys.stdout.write(text)
        return 0
    try:
        with open(args.output, "w") as f:
            f.write(text)
    except OSError as e:
        sys.stderr.write("pupper urdf: error: cannot write %r: %s\n" % (args.output, e))
        return 1
    revolute = sum(1 for j in d.joints if j.kind == "revolute")
    print("wrote %s: %d links, %d revolute joints, total mass %.3f kg" % (
        args.output, len(d.links), revolute, d.total_mass_kg))
    return 0
