"""dvrk_radioguide: autonomous radiotracer localisation with a gamma probe on a dVRK PSM.

The modules of this package (but ``dvrk_radioguide.ros``) are plain Python on numpy and
torch and never import rospy; see docs/architecture.md.
"""
__version__ = "0.1.0"
