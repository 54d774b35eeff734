"""The probe calibration node: ``rosrun dvrk_radioguide calibrate_probe.py _out:=my_probe.yaml``.

The calibration (``run.calibration.CalibrationRun``) on the localisation node's transport: the
same topics, parameters and operator flow (every move asked first; without a console, answers on
``~confirm``), and the calibration's own parameters (``run.calibration.CALIBRATION_PARAMS``).
Exit codes as the localisation node's: 0 the probe file written, 2 bad parameters or set-up, 3
stopped by the operator, 4 stopped by the robot, a sensor or the safety envelope.
"""
import rospy

from ..run.calibration import CalibrationRun, read_calibration_params
from ..run.localize_run import run_localization
from . import lockstep
from .localize_node import RosTransport, exit_after_run, startup_failed
from .stack_dump import dump_stacks_on_sigusr1

NAME = "calibrate_probe"


def main():
    dump_stacks_on_sigusr1()
    rospy.init_node(NAME)
    lockstep.join()  # before any topic; does nothing unless the bench runs a lockstep clock
    code = run_localization(rospy.get_param("~", {}), bool(rospy.get_param("/use_sim_time", False)),
                            rospy.get_param("/sim_clock/step", 0.005), RosTransport.for_setup,
                            startup_failed=startup_failed,
                            read=read_calibration_params, run_class=CalibrationRun, name=NAME)
    exit_after_run(code, "%s finished" % NAME)
