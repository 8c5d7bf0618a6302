"""A real S3 protocol server for tests: moto's server mode on a free local port, with the standard AWS
variables pointing at it (what a deployment sets to reach MinIO)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

from service.testing.harness import free_port


class S3Server:
    """moto's threaded server; ``stop`` and ``start`` again on the same port keep its objects (its
    backends live in this process), so a test can take the store down and bring it back."""

    def __init__(self, port: int | None = None) -> None:
        from moto.server import ThreadedMotoServer

        self.port = port or free_port()
        self.endpoint = f"http://127.0.0.1:{self.port}"
        self._server_cls = ThreadedMotoServer
        self._server = None

    def start(self) -> None:
        import logging

        logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one line per request otherwise
        self._server = self._server_cls(ip_address="127.0.0.1", port=self.port, verbose=False)
        self._server.start()

    def stop(self) -> None:
        if self._server is not None:
            self._server.stop()
            self._server = None

    @property
    def env(self) -> dict[str, str]:
        return {
            "AWS_ENDPOINT_URL": self.endpoint,
            "AWS_ACCESS_KEY_ID": "meshtex-test",
            "AWS_SECRET_ACCESS_KEY": "meshtex-test-secret",
            "AWS_REGION": "us-east-1",
        }

    def create_bucket(self, name: str) -> None:
        import boto3

        boto3.client("s3", endpoint_url=self.endpoint, **_creds(self.env)).create_bucket(Bucket=name)


def _creds(env: dict[str, str]) -> dict[str, str]:
    return {
        "aws_access_key_id": env["AWS_ACCESS_KEY_ID"],
        "aws_secret_access_key": env["AWS_SECRET_ACCESS_KEY"],
        "region_name": env["AWS_REGION"],
    }


@contextmanager
def s3_server(bucket: str = "meshtex-test") -> Iterator[S3Server]:
    """A started server with ``bucket`` and the AWS variables set in this process (restored after)."""
    server = S3Server()
    server.start()
    saved = {k: os.environ.get(k) for k in server.env}
    os.environ.update(server.env)
    try:
        server.create_bucket(bucket)
        yield server
    finally:
        server.stop()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
