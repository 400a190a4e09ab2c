"""A service refuses, at start and naming the file, certificates that TLS would refuse later:
another role's, expired or not yet valid, of another CA, or with a key that is not theirs."""

from __future__ import annotations

import datetime
import re
import shutil
from pathlib import Path

import pytest
from inkjet.runtime.certs import (
    VALID_DAYS,
    CertificateError,
    Identity,
    check_identity,
    create_ca,
    create_cluster,
    issue,
)
from inkjet.runtime.lifecycle import run_service
from inkjet.runtime.session import SessionSettings


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("certs")
    create_cluster(directory)
    return directory


@pytest.fixture
def copy(certs: Path, tmp_path: Path) -> Path:
    """A copy of the cluster's certificates that a test may spoil."""
    shutil.copytree(certs, tmp_path / "certs")
    return tmp_path / "certs"


def test_every_role_s_own_certificate_passes(certs: Path) -> None:
    for role in ("router", "coordinator", "worker", "plant-sim", "client"):
        assert Identity.of(certs, role).certificate == certs / f"{role}.pem"


def test_another_role_s_certificate_is_refused_naming_file_and_both_roles(copy: Path) -> None:
    shutil.copy(copy / "coordinator.pem", copy / "worker.pem")
    shutil.copy(copy / "coordinator.key", copy / "worker.key")
    with pytest.raises(CertificateError) as refused:
        Identity.of(copy, "worker")
    assert str(refused.value).startswith(
        f"{copy / 'worker.pem'} is the certificate of 'coordinator', not of 'worker'"
    )
    assert "--issue worker" in str(refused.value)


def test_an_expired_certificate_is_refused_with_its_end_date(certs: Path) -> None:
    identity = Identity(certs / "ca.pem", certs / "worker.pem", certs / "worker.key")
    later = datetime.datetime.now(datetime.UTC) + datetime.timedelta(days=VALID_DAYS + 1)
    with pytest.raises(CertificateError, match=r"worker\.pem expired on \d{4}-\d\d-\d\d"):
        check_identity(identity, "worker", now=later)


def test_certificates_not_yet_valid_point_at_the_clock(certs: Path) -> None:
    identity = Identity(certs / "ca.pem", certs / "worker.pem", certs / "worker.key")
    earlier = datetime.datetime.now(datetime.UTC) - datetime.timedelta(days=1)
    with pytest.raises(CertificateError, match=r"ca\.pem is not valid before .*check the clock"):
        check_identity(identity, "worker", now=earlier)


def test_an_expired_ca_is_refused_before_the_certificate(certs: Path) -> None:
    identity = Identity(certs / "ca.pem", certs / "worker.pem", certs / "worker.key")
    much_later = datetime.datetime.now(datetime.UTC) + datetime.timedelta(days=4000)
    with pytest.raises(CertificateError, match=r"ca\.pem expired on"):
        check_identity(identity, "worker", now=much_later)


def test_a_certificate_of_another_ca_is_refused(copy: Path, tmp_path: Path) -> None:
    create_ca(tmp_path / "other")
    issue(tmp_path / "other", "worker", out=tmp_path / "other-certs")
    for name in ("worker.pem", "worker.key"):
        shutil.copy(tmp_path / "other-certs" / name, copy / name)
    with pytest.raises(
        CertificateError, match=r"worker\.pem was not issued by the CA in .*ca\.pem"
    ):
        Identity.of(copy, "worker")


def test_a_key_that_is_not_the_certificate_s_is_refused(copy: Path) -> None:
    shutil.copy(copy / "coordinator.key", copy / "worker.key")
    with pytest.raises(CertificateError, match=r"worker\.key is not the key of .*worker\.pem"):
        Identity.of(copy, "worker")


@pytest.mark.parametrize("name", ["ca.pem", "worker.pem", "worker.key"])
def test_a_file_that_is_not_pem_is_refused_by_name(copy: Path, name: str) -> None:
    (copy / name).write_text("not a PEM file\n")
    with pytest.raises(CertificateError, match=rf"{re.escape(name)} is not a readable PEM"):
        Identity.of(copy, "worker")


def test_a_service_with_a_wrong_certificate_logs_one_line_and_exits_2(
    copy: Path, caplog: pytest.LogCaptureFixture
) -> None:
    class WorkerSettings(SessionSettings):
        certificate_role = "worker"

    shutil.copy(copy / "plant-sim.pem", copy / "worker.pem")
    argv = ["--connect", "tls/127.0.0.1:1", "--certs", str(copy)]
    with pytest.raises(SystemExit) as exited:
        run_service("inkjet-region-worker", WorkerSettings, lambda *_: None, argv)
    assert exited.value.code == 2
    assert caplog.messages == [
        f"inkjet-region-worker: bad settings: {copy / 'worker.pem'} is the certificate of "
        "'plant-sim', not of 'worker': issue one with `inkjet cluster certs CA_DIR --issue worker`"
    ]
