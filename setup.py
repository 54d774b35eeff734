# Used by catkin_python_setup(); do not run directly (see README).
from setuptools import setup
from catkin_pkg.python_setup import generate_distutils_setup

setup(**generate_distutils_setup(packages=["dvrk_radioguide", "dvrk_radioguide.ros"], package_dir={"": "src"}))
