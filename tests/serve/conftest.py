"""Fixtures for tests/serve; the helpers live in serve_testkit.py beside this file."""

from __future__ import annotations

import os
import sys

import pytest

sys.path.insert(0, os.path.dirname(__file__))

from serve_testkit import PointRobot, make_server, train_tiny_checkpoint  # noqa: E402

from icwm.serve.server import ServerThread  # noqa: E402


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
