"""Shared fixtures: a real Zenoh router in this process, on a free loopback port."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from deploy.runtime.session import free_tcp_endpoint, start_router


def _serve_router() -> Iterator[str]:
    endpoint = free_tcp_endpoint()
    session = start_router([endpoint])
    try:
        yield endpoint
    finally:
        session.close()


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    """The endpoint (``tcp/127.0.0.1:PORT``) of a router shared by one test module."""
    yield from _serve_router()


@pytest.fixture(scope="module")
def endpoint() -> Iterator[str]:
    """Same as ``router``, under the name some modules use for it."""
    yield from _serve_router()
