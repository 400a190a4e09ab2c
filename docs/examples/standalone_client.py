"""A client of an inkjet cluster written from docs/protocol.md and docs/security.md alone.

It needs zenoh, numpy and yaml, not the inkjet package: it submits a job, follows its
progress messages and fetches its result files, over mutual TLS with a client certificate
made by ``inkjet cluster certs``::

    python docs/examples/standalone_client.py docs/examples/tiny_job.yaml \
        --endpoint tls/127.0.0.1:7447 --certs .inkjet/certs --out result

Exit code 0 when the job is done, 1 when it failed or was cancelled.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import struct
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml
import zenoh

VERSION = 4
MAGIC = b"INKJ"
PREFIX = struct.Struct("<4sI")  # magic, header length (little-endian)
DTYPES = {"float64": "<f8", "int64": "<i8", "int32": "<i4", "uint8": "u1", "bool": "?"}
TERMINAL = {"done", "failed", "cancelled"}


def encode(kind: str, body: dict[str, Any]) -> bytes:
    """A frame without arrays; the ids left out take their defaults (no job, no layer)."""
    header = {"version": VERSION, "kind": kind, "sender": "cli", "body": body, "arrays": []}
    head = json.dumps(header).encode()
    return PREFIX.pack(MAGIC, len(head)) + head


def decode(frame: bytes) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The header and the arrays of one frame."""
    magic, length = PREFIX.unpack_from(frame)
    if magic != MAGIC:
        raise ValueError("not an inkjet frame")
    header = json.loads(frame[PREFIX.size : PREFIX.size + length])
    if header["version"] != VERSION:
        raise ValueError(f"protocol version {header['version']}, this client speaks {VERSION}")
    arrays, offset = {}, PREFIX.size + length
    for layout in header["arrays"]:
        dtype, count = np.dtype(DTYPES[layout["dtype"]]), math.prod(layout["shape"])
        values = np.frombuffer(frame, dtype, count=count, offset=offset)
        arrays[layout["name"]] = values.reshape(layout["shape"])
        offset += count * dtype.itemsize
    return header, arrays


def zenoh_config(endpoint: str, certs: Path | None, user: str) -> zenoh.Config:
    """A client session to the router: mutual TLS with ``user``'s certificate if ``certs``."""
    settings: dict[str, Any] = {
        "mode": "client",
        "connect/endpoints": [endpoint],
        "scouting/multicast/enabled": False,
    }
    if certs is not None:
        settings["transport/link/protocols"] = ["tls"]
        settings["transport/link/tls"] = {
            "root_ca_certificate": str(certs / "ca.pem"),
            "enable_mtls": True,
            "verify_name_on_connect": True,
            "connect_certificate": str(certs / f"{user}.pem"),
            "connect_private_key": str(certs / f"{user}.key"),
        }
    config = zenoh.Config()
    for key, value in settings.items():
        config.insert_json5(key, json.dumps(value))
    return config


class Api:
    """Queries on ``{ns}/coordinator/api/{user}/{action}``."""

    def __init__(self, session: zenoh.Session, namespace: str, user: str) -> None:
        self.session, self.namespace, self.user = session, namespace, user

    def call(self, action: str, **fields: Any) -> list[tuple[dict, dict[str, np.ndarray]]]:
        """(data, arrays) of every reply; ``result`` sends one per file."""
        key = f"{self.namespace}/coordinator/api/{self.user}/{action}"
        replies = self.session.get(
            key,
            payload=encode("request", {"action": action, **fields}),
            timeout=30.0,
            consolidation=zenoh.ConsolidationMode.NONE,  # else only one reply per key arrives
        )
        answers = []
        for reply in replies:
            if reply.ok is None:
                continue
            header, arrays = decode(reply.ok.payload.to_bytes())
            body = header["body"]
            if not body["ok"]:
                raise SystemExit(f"{action} refused: {body['reason']}")
            answers.append((body["data"], arrays))
        if not answers:
            raise SystemExit(f"no coordinator answered on {key}")
        return answers


def follow(api: Api, updates: queue.Queue[bytes], job_id: str) -> str:
    """Print the job's progress until it ends; its final status."""
    status = ""
    while status not in TERMINAL:
        try:
            header, _ = decode(updates.get(timeout=5.0))
        except queue.Empty:  # nothing for a while: ask, in case a message was missed
            status = api.call("status", job_id=job_id)[0][0]["job"]["status"]
            continue
        if header["job"] == job_id:
            progress = header["body"]
            status = progress["status"]
            print(f"{status}: {progress['layers_done']}/{progress['layers']} {progress['message']}")
    return status


def save_result(api: Api, job_id: str, out: Path) -> list[str]:
    """Write every file of the job's result under ``out``; their relative paths."""
    answers = api.call("result", job_id=job_id)
    files = {name: array for _, arrays in answers for name, array in arrays.items()}
    expected = answers[0][0]["files"]
    if len(files) != expected:
        raise SystemExit(f"{len(files)} of the result's {expected} files arrived")
    for name, content in files.items():
        target = (out / name).resolve()
        if not target.is_relative_to(out.resolve()):
            raise SystemExit(f"the result names a file outside {out}: {name}")
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(content.tobytes())
    return sorted(files)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("job", type=Path, help="a job document (YAML)")
    parser.add_argument("--endpoint", default="tls/127.0.0.1:7447")
    parser.add_argument("--certs", type=Path, help="ca.pem, {user}.pem, {user}.key")
    parser.add_argument("--user", default="client")
    parser.add_argument("--namespace", default="inkjet")
    parser.add_argument("--out", type=Path, default=Path("result"))
    args = parser.parse_args()
    config = yaml.safe_load(args.job.read_text())
    updates: queue.Queue[bytes] = queue.Queue()
    with zenoh.open(zenoh_config(args.endpoint, args.certs, args.user)) as session:
        api = Api(session, args.namespace, args.user)
        progress = f"{args.namespace}/job/*/progress"  # subscribe first: miss no message
        subscriber = session.declare_subscriber(
            progress, lambda sample: updates.put(sample.payload.to_bytes())
        )
        submitted = api.call("submit", config=config)[0][0]
        job_id = submitted["job_id"]
        print(f"submitted {job_id}: {submitted['layers']} layers")
        status = follow(api, updates, job_id)
        subscriber.undeclare()
        names = save_result(api, job_id, args.out)
    print(f"job {job_id} {status}; {len(names)} files in {args.out}")
    metrics = json.loads((args.out / "metrics.json").read_text()) if status == "done" else {}
    for controller, figures in metrics.items():
        print(f"{controller}: RMS error {figures['rms_error_mm']:.4f} mm")
    return 0 if status == "done" else 1


if __name__ == "__main__":
    sys.exit(main())
