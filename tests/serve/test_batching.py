"""Cross-session batching with a real (tiny, briefly trained) checkpoint: one forward pass for
several sessions gives every session exactly the chunk it would get alone."""

from __future__ import annotations

import copy
import threading
import time

import numpy as np
import torch
from websockets.sync.client import connect

from icwm.client import PolicyClient
from icwm.serve.batching import InferCall, predict_batch
from icwm.serve.server import PolicyServer, ServerOptions, ServerThread
from icwm.types import ClipPool
from support.openpi_wire import openpi_pack, openpi_unpack
from support.serve_testkit import K


def random_pool(rng: np.random.Generator, m: int = 20) -> ClipPool:
    kp = lambda: rng.uniform(-1, 1, (m, K, 2)).astype(np.float32)  # noqa: E731
    return ClipPool(kp(), rng.uniform(-1, 1, (m, 5, 7)).astype(np.float32), kp(), {})


def noisy_policy(run):
    """The checkpoint's policy with noise on its weights: after 4 training steps its chunks
    barely depend on the input, and equal chunks would make the checks below trivial."""
    from icwm.policy.loading import load_policy

    policy = load_policy(run)
    torch.manual_seed(0)
    with torch.no_grad():
        for w in policy.model.parameters():
            w.add_(torch.randn_like(w) * 0.5)
    return policy


def test_a_batched_forward_pass_equals_one_call_per_session(trained_run):
    base = noisy_policy(trained_run)
    rng = np.random.default_rng(0)
    policies = [base.fork() for _ in range(5)]
    for p in policies:
        p.set_context(random_pool(rng))
    obs = [{"keypoints": rng.uniform(-1, 1, (K, 2)).astype(np.float32)} for _ in policies]
    states = [copy.deepcopy(p.rng) for p in policies]
    calls = [
        InferCall(p, o, "reach the red block", 7, {}) for p, o in zip(policies, obs, strict=True)
    ]
    batched = predict_batch(calls)
    for p, state in zip(policies, states, strict=True):
        p.rng = state
    alone = [p.predict_action(o, "reach the red block") for p, o in zip(policies, obs, strict=True)]
    for b, a in zip(batched, alone, strict=True):
        np.testing.assert_array_equal(b, a)
    assert len({b.tobytes() for b in batched}) > 1  # the sessions' pools matter


def test_the_server_batches_sessions_and_each_gets_its_own_chunks(trained_run):
    policy = noisy_policy(trained_run)
    opts = ServerOptions(port=0, ping_interval_s=None, max_batch=8, batch_window_ms=200)
    srv = PolicyServer(policy, opts)
    n, steps = 4, 3
    rng = np.random.default_rng(1)
    pools = [random_pool(rng) for _ in range(n)]
    queries = [[rng.uniform(-1, 1, (K, 2)).astype(np.float32) for _ in range(steps)]] * n
    got: dict[int, list] = {i: [] for i in range(n)}
    batch_sizes: list[int] = []
    with ServerThread(srv) as url:
        clients = [PolicyClient(url) for _ in range(n)]
        for c, pool in zip(clients, pools, strict=True):
            c.send_pool(pool.start_obs, pool.actions, pool.end_obs)
        states = {c.session_id: copy.deepcopy(srv.sessions[c.session_id].policy.rng)
                  for c in clients}  # fmt: skip
        barrier = threading.Barrier(n)

        def robot(i: int) -> None:
            for q in queries[i]:
                barrier.wait()
                got[i].append(clients[i].infer({"keypoints": q}, "reach the red block"))
                batch_sizes.append(clients[i].last_timing["batch"])

        threads = [threading.Thread(target=robot, args=(i,)) for i in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert max(batch_sizes) > 1 and max(srv.runner.batches) > 1
        for i, c in enumerate(clients):
            reference = policy.fork()
            reference.set_context(pools[i])
            reference.rng = states[c.session_id]
            for q, chunk in zip(queries[i], got[i], strict=True):
                want = reference.predict_action({"keypoints": q}, "reach the red block")
                np.testing.assert_array_equal(chunk, want)
            c.close()
        assert len({chunk.tobytes() for chunks in got.values() for chunk in chunks}) > 1


def test_openpi_client_runs_a_trained_icwm_checkpoint(trained_run):
    from icwm.policy.loading import load_policy

    srv = PolicyServer(load_policy(trained_run), ServerOptions(port=0, openpi_probes=3))
    with ServerThread(srv) as url:
        ws = connect(url, proxy=None, compression=None)
        ws.recv(timeout=5)
        rng = np.random.default_rng(2)
        phases = []
        for _ in range(5):
            obs = {"observation/keypoints": rng.uniform(-1, 1, (K, 2)),  # float64 is accepted
                   "prompt": "reach the red block"}  # fmt: skip
            ws.send(openpi_pack(obs))
            reply = openpi_unpack(ws.recv(timeout=30))
            phases.append(reply["icwm"]["phase"])
            assert reply["actions"].shape == (5, 7) and np.isfinite(reply["actions"]).all()
        assert phases == ["probing"] * 3 + ["acting"] * 2
        (session,) = srv.sessions.values()
        assert session.policy.pool.actions.shape == (3, 5, 7)
        ws.close()


def test_the_runner_waits_only_for_the_sessions_of_the_last_batch():
    from icwm.serve.batching import InferenceRunner
    from icwm.serve.echo_policy import ContextEchoPolicy
    from support.serve_testkit import OBS_SHAPE

    policy = ContextEchoPolicy(obs_shape=OBS_SHAPE, variant="mv", delay_ms=150)
    image = {"image": np.zeros(OBS_SHAPE, np.uint8)}
    runner = InferenceRunner(max_batch=8, window_ms=400)

    def call():
        return runner.submit(InferCall(policy, image, "x", 7, {}))

    try:
        first = call()  # alone: runs at once, no wait for company
        time.sleep(0.05)
        queued = [call() for _ in range(3)]  # queued behind it: one batch of 3
        assert first.result(5)["timing"]["queue_ms"] < 100
        for f in queued:
            assert f.result(5)["timing"]["batch"] == 3
        late = [call()]  # the 3 sessions come back at different times: still one batch
        time.sleep(0.15)
        late += [call(), call()]
        assert [f.result(5)["timing"]["batch"] for f in late] == [3, 3, 3]
        assert runner.batches == [1, 3, 3]
    finally:
        runner.close()
