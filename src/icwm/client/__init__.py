"""icwm.client: the robot-side client of ``icwm serve`` (numpy, msgpack, websockets only).

``PolicyClient`` talks to the server; ``RobotInterface`` is what a robot offers it;
``icwm.client.ur5e`` has the UR5e kinematics and workspace box; ``icwm.client.sim_robot``
adapts the simulated tabletop (imports MuJoCo only when used).

What the robot side shares with the simulators and the server is numpy only and imported
from one place each: rotations from ``icwm.geometry``, probe targets from
``icwm.envs.probe_targets``, the wire format from ``icwm.serve.protocol``. Importing this
package loads neither torch nor MuJoCo (``tests/test_geometry.py``).
"""

from icwm.client.client import PolicyClient
from icwm.client.robot import PROBE_STRATEGIES, RobotInterface, probe, sample_probe_target

__all__ = ["PROBE_STRATEGIES", "PolicyClient", "RobotInterface", "probe", "sample_probe_target"]
