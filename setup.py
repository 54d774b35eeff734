# Used by catkin_python_setup(); do not run directly (see README).
from setuptools import setup
from catkin_pkg.python_setup import generate_distutils_setup

PACKAGES = ["dvrk_radioguide"] + ["dvrk_radioguide." + sub for sub in (
    "robot", "probe", "control", "sim", "learning", "run", "ros")]

setup(**generate_distutils_setup(packages=PACKAGES, package_dir={"": "src"}))
