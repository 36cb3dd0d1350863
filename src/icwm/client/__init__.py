"""icwm.client: the robot-side client of ``icwm serve`` (numpy, msgpack, websockets only).

``PolicyClient`` talks to the server; ``RobotInterface`` is what a robot offers it;
``icwm.client.ur5e`` has the UR5e kinematics and workspace box; ``icwm.client.sim_robot``
adapts the simulated tabletop (imports MuJoCo only when used).
"""

from icwm.client.client import PolicyClient
from icwm.client.robot import PROBE_STRATEGIES, RobotInterface, probe, sample_probe_target

__all__ = ["PROBE_STRATEGIES", "PolicyClient", "RobotInterface", "probe", "sample_probe_target"]
