"""Fixtures shared by the tests."""

from __future__ import annotations

from contextlib import AbstractContextManager
from typing import Any

import pytest
from helpers import LocalCluster, StartCluster, local_cluster
from images import BUILD, docker_unavailable


@pytest.fixture(scope="session")
def start_cluster(tmp_path_factory: pytest.TempPathFactory) -> StartCluster:
    """Starts :func:`helpers.local_cluster` in a fresh directory named after its namespace."""

    def start(namespace: str, **options: Any) -> AbstractContextManager[LocalCluster]:
        return local_cluster(tmp_path_factory.mktemp(namespace) / ".inkjet", namespace, **options)

    return start


def needs_images(item: pytest.Item) -> bool:
    return any(item.get_closest_marker(mark) for mark in ("docker", "swarm"))


@pytest.hookimpl(trylast=True)  # after ``-m`` and ``-k`` have deselected
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The Docker and Swarm tests last, in their order, with the image build started now:
    on a fresh machine it takes minutes, which the rest of the suite covers."""
    items.sort(key=needs_images)
    wanted = any(needs_images(item) for item in items) and not config.option.collectonly
    if wanted and docker_unavailable() is None:
        BUILD.start()


def pytest_sessionfinish(session: pytest.Session) -> None:
    BUILD.stop()
