"""``tiltlink calibrate METHOD`` (issue 3): fit the calibration from a file or live, guided; report; write.

Methods (``tiltlink.calibration`` holds the pure fits):

* ``sweep``  the paper's regression: rows with known ``alpha_deg,beta_deg`` (tilt table, inclinometer)
* ``three``  the paper's quick method: rows labelled ``pose`` = level, pitch90, roll90
* ``poses``  six or more still poses in any orientation (ArduPilot style), any ``pose`` labels
* ``level``  the vehicle standing level: sets the ``[mount]`` trim
* ``temperature``  still data with ``temp_c`` spanning >= 10 degC: offset (and gain) drift
* ``gyro``   the gyro's bias at rest (rows with ``gx,gy,gz``, rad/s): ``[gyro] initial_bias_rad_s``
* ``align``  live only, the vehicle at rest beside its autopilot: the ``[mount]`` trim that makes
  tiltlink agree with the autopilot's ATTITUDE (issue 20; ``--connect``, ``--align-s``)

From a file: ``tiltlink calibrate METHOD INPUT.csv [--config FILE] [--write]``.
Live: ``tiltlink calibrate METHOD --live [--config FILE] [--write]`` reads the configured sensor,
prompts for each pose on stdout and waits for Enter on stdin, waits until the sensor is still
(stillness detector on the raw samples), averages with a progress bar, rejects a pose that moved
or repeats an earlier one, and records the accepted samples to a CSV (``--record``), then fits that
file exactly as the file mode would. On the ``sim`` driver the sim turns itself into each pose
(``SimSensor.move_to``), standing in for the person.

``--write`` updates ``[calibration]`` (or ``[mount]`` trim) of the ``--config`` file in place with
tomlkit, keeping comments and other settings, after copying the file to ``FILE.<UTC>.bak``. A refused
fit writes nothing (exit code 2).
"""

from tiltlink.app.calibrate.command import METHODS, add_arguments, command
from tiltlink.app.calibrate.csv_input import CalibrationData, read_input
from tiltlink.app.calibrate.fitting import fit
from tiltlink.app.calibrate.guided import plan
from tiltlink.app.calibrate.report import format_gyro_report, format_report
from tiltlink.app.calibrate.writeback import fitted_comment, updates_for, write_config, write_gyro_config

__all__ = [
    "METHODS",
    "CalibrationData",
    "add_arguments",
    "command",
    "fit",
    "fitted_comment",
    "format_gyro_report",
    "format_report",
    "plan",
    "read_input",
    "updates_for",
    "write_config",
    "write_gyro_config",
]
