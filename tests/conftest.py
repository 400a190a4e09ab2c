"""Fixtures shared by the tests."""

from __future__ import annotations

from contextlib import AbstractContextManager
from typing import Any

import pytest
from helpers import LocalCluster, StartCluster, local_cluster


@pytest.fixture(scope="session")
def start_cluster(tmp_path_factory: pytest.TempPathFactory) -> StartCluster:
    """Starts :func:`helpers.local_cluster` in a fresh directory named after its namespace."""

    def start(namespace: str, **options: Any) -> AbstractContextManager[LocalCluster]:
        return local_cluster(tmp_path_factory.mktemp(namespace) / ".inkjet", namespace, **options)

    return start
