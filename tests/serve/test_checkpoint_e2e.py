"""End to end with a real (tiny, briefly trained) checkpoint: ``icwm.train`` writes it,
``icwm.policy.loading.load_policy`` loads it, the server serves it on loopback, the
simulated tabletop robot probes through the client and then runs an episode."""

from __future__ import annotations

import copy

import numpy as np

from icwm.client import PolicyClient
from icwm.client.sim_robot import SimRobot
from icwm.serve.server import PolicyServer, ServerOptions, ServerThread
from support.serve_testkit import K


def test_trained_checkpoint_serves_a_probed_sim_robot(trained_run):
    from icwm.envs import make_env
    from icwm.policy.loading import load_policy

    policy = load_policy(trained_run)
    server = PolicyServer(policy, ServerOptions(port=0, ping_interval_s=None))
    assert server.meta.obs_shape == (K, 2) and server.meta.clip_steps == 5
    env = make_env("tabletop", task="reach_red_block", obs_mode="keypoints")
    robot = SimRobot(env, seed=0)
    try:
        with ServerThread(server) as url:
            client = PolicyClient(url)
            assert client.metadata["variant"] == "icwm" and client.metadata["chunk_size"] == 5
            assert client.probe(robot, n_probes=20, seed=0)["pool_size"] == 20
            (session,) = server.sessions.values()
            served = session.policy
            assert served is not policy and served.pool.actions.shape == (20, 5, 7)
            assert policy.pool is None  # the loaded policy itself holds no session's pool
            # A reference copy with the same pool and the same RNG state must give exactly
            # the served chunks: the wire path adds nothing and loses nothing.
            reference = policy.fork()
            reference.set_context(session.pool())
            steps = 0
            while steps < 20:
                obs = robot.get_observation()
                reference.rng = copy.deepcopy(served.rng)
                want = reference.predict_action({"keypoints": obs["keypoints"]}, robot.instruction)
                chunk = client.infer(obs, robot.instruction)
                np.testing.assert_array_equal(chunk, want)
                assert chunk.shape == (5, 7) and np.isfinite(chunk).all()
                for action in chunk:
                    robot.move_ee_delta(action)
                    steps += 1
            assert env.steps == 20
            client.close()
    finally:
        env.close()
