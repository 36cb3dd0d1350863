"""Fixtures for tests/serve; the helpers live in tests/support/serve_testkit.py."""

from __future__ import annotations

import pytest

from icwm.serve.server import ServerThread
from support.serve_testkit import PointRobot, make_server, train_tiny_checkpoint


@pytest.fixture
def point_robot():
    return PointRobot()


@pytest.fixture
def server():
    """(PolicyServer, url) running in a background thread on 127.0.0.1."""
    srv = make_server(max_message_bytes=2**20)
    with ServerThread(srv) as url:
        yield srv, url


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory):
    """A tiny trained icwm keypoints checkpoint (serve_testkit.train_tiny_checkpoint)."""
    return train_tiny_checkpoint(tmp_path_factory.mktemp("ckpt"))
