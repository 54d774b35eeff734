#!/usr/bin/env python3
"""Write urdf/psm_prograsp_probe.urdf from the PSM's modified-DH table (ProGrasp 420093).

Usage: generate_psm_urdf.py [--output PATH] [--check]
  --check  only compare the file with what would be written; exit 1 if it differs.
"""
import argparse
import sys

from dvrk_radioguide import paths
from dvrk_radioguide.robot import kinematics


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", default=paths.package_file(*kinematics.URDF_FILE))
    parser.add_argument("--check", action="store_true")
    args = parser.parse_args(argv)
    text = kinematics.default_urdf_xml()
    if args.check:
        try:
            with open(args.output) as stream:
                same = stream.read() == text
        except IOError:
            same = False
        print("%s is %s" % (args.output, "up to date" if same else "out of date: rerun without --check"))
        return 0 if same else 1
    with open(args.output, "w") as stream:
        stream.write(text)
    print("wrote %s" % args.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
