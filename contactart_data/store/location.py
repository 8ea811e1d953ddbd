"""Where a dataset lives: a local folder, or a prefix of an S3-compatible bucket (`s3://bucket/prefix`).

The endpoint and credentials of an S3 dataset come from the environment, as every AWS tool reads them:
`AWS_ENDPOINT_URL` (or `contactart --endpoint URL`, which sets it), `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`,
`AWS_SESSION_TOKEN`, `AWS_REGION` / `AWS_DEFAULT_REGION`, read when the URL is parsed and kept with the location
(so a pickled location reaches the same endpoint in another process). Without a key in the environment icechunk's
own credential chain is used (instance profiles, `~/.aws`). A location prints as its URL alone: no endpoint
credentials are ever part of a message (tests/test_scale.py checks the secret never appears).
"""

from __future__ import annotations

import os
import re
import socket
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path

import icechunk

from contactart_data.errors import StoreError

S3_SCHEME = "s3://"
DEFAULT_REGION = "us-east-1"
# S3 error codes icechunk passes through ("unhandled error (NoSuchBucket)"), in words.
_S3_CODES = {
    "NoSuchBucket": "the bucket does not exist",
    "InvalidAccessKeyId": "the access key is not known to the endpoint (check AWS_ACCESS_KEY_ID)",
    "SignatureDoesNotMatch": "the secret key is wrong (check AWS_SECRET_ACCESS_KEY)",
    "AccessDenied": "access denied",
    "ExpiredToken": "the session token has expired",
    "InvalidToken": "the session token is invalid",
    "SlowDown": "the endpoint asks to slow down",
}
_CODE = re.compile(r"unhandled error \((\w+)\)|code: \"(\w+)\"")
# The environment a location is read with, captured when it is parsed: a pickled location (a Dataset or a loader
# sent to DataLoader workers) carries it, so a worker forked from a forkserver started before these were set
# still reaches the same endpoint (tests/test_scale.py: the forkserver of an earlier test had none).
S3_ENV = ("AWS_ENDPOINT_URL", "AWS_ENDPOINT_URL_S3", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY",
          "AWS_SESSION_TOKEN", "AWS_REGION", "AWS_DEFAULT_REGION")


def is_s3(path: str | os.PathLike) -> bool:
    """Whether `path` names an S3 dataset (`s3://bucket/prefix`)."""
    return str(path).startswith(S3_SCHEME)


@dataclass(frozen=True)
class S3Location:
    """A dataset under `prefix` in `bucket`, with the AWS_* environment it was parsed in (never printed)."""

    bucket: str
    prefix: str
    env: tuple[tuple[str, str], ...] = field(default=(), repr=False, compare=False)

    @classmethod
    def parse(cls, url: str) -> S3Location:
        """`s3://bucket/prefix` (prefix may be empty or nested) to a location; StoreError on a malformed URL."""
        parsed = urllib.parse.urlparse(url)
        bucket, prefix = parsed.netloc, parsed.path.strip("/")
        if parsed.scheme != "s3" or not re.fullmatch(r"[a-z0-9][a-z0-9.-]{1,61}[a-z0-9]", bucket or ""):
            raise StoreError(f"bad S3 URL {url!r}: use s3://bucket/prefix (bucket: 3-63 lower-case letters, "
                             "digits, '.' and '-')")
        if parsed.query or parsed.params or parsed.fragment or "@" in url:
            raise StoreError(f"bad S3 URL {url!r}: credentials and options come from the environment "
                             "(AWS_ACCESS_KEY_ID, AWS_ENDPOINT_URL, ...), not the URL")
        return cls(bucket, prefix, tuple((k, os.environ[k]) for k in S3_ENV if os.environ.get(k)))

    def __str__(self) -> str:
        return f"{S3_SCHEME}{self.bucket}/{self.prefix}" if self.prefix else f"{S3_SCHEME}{self.bucket}"

    @property
    def name(self) -> str:
        """The last component of the prefix (or the bucket), as Path.name is for a folder."""
        return self.prefix.rsplit("/", 1)[-1] if self.prefix else self.bucket

    def get(self, name: str) -> str | None:
        """An AWS_* variable as it was when the location was parsed."""
        return dict(self.env).get(name) or None

    def endpoint(self) -> str | None:
        """The endpoint URL from the environment, or None for AWS itself."""
        return self.get("AWS_ENDPOINT_URL_S3") or self.get("AWS_ENDPOINT_URL")

    def region(self) -> str:
        """The region from the environment (us-east-1 when none is set; local servers ignore it)."""
        return self.get("AWS_REGION") or self.get("AWS_DEFAULT_REGION") or DEFAULT_REGION

    def storage(self) -> icechunk.Storage:
        """icechunk's S3 storage for this location, endpoint and credentials from the environment."""
        endpoint = self.endpoint()
        key, secret = self.get("AWS_ACCESS_KEY_ID"), self.get("AWS_SECRET_ACCESS_KEY")
        region = self.region()
        common = dict(
            bucket=self.bucket, prefix=self.prefix or None, region=region, endpoint_url=endpoint,
            allow_http=bool(endpoint and endpoint.startswith("http://")),
            # Path-style addressing for a custom endpoint (MinIO, SeaweedFS, Ceph): virtual-host style needs DNS
            # per bucket, which local servers do not have.
            force_path_style=endpoint is not None,
        )
        if key and secret:
            return icechunk.s3_storage(**common, access_key_id=key, secret_access_key=secret,
                                       session_token=self.get("AWS_SESSION_TOKEN"))
        return icechunk.s3_storage(**common, from_env=True)

    def check_reachable(self, timeout: float = 3.0) -> None:
        """StoreError at once when the endpoint's port does not answer (icechunk's own retries take ~18 s)."""
        endpoint = self.endpoint()
        if endpoint is None:
            return
        parsed = urllib.parse.urlparse(endpoint)
        host, port = parsed.hostname, parsed.port or (443 if parsed.scheme == "https" else 80)
        if not host:
            raise StoreError(f"{self}: bad endpoint URL {endpoint!r} (AWS_ENDPOINT_URL)")
        try:
            socket.create_connection((host, port), timeout=timeout).close()
        except OSError as exc:
            why = exc.strerror or type(exc).__name__
            raise StoreError(f"{self}: cannot reach the endpoint {_safe_endpoint(endpoint)} ({why.lower()})") from None

    def failure(self, exc: BaseException) -> str | None:
        """A one-line explanation of an icechunk error that is about this location's S3 access, else None."""
        text = str(exc)
        match = _CODE.search(text)
        if match:
            code = match.group(1) or match.group(2)
            if code in _S3_CODES:
                return f"{self}: {_S3_CODES[code]} ({code}; endpoint {_safe_endpoint(self.endpoint())})"
        if "dispatch failure" in text or "tcp connect error" in text:
            return f"{self}: cannot reach the endpoint {_safe_endpoint(self.endpoint())}"
        return None


def _safe_endpoint(endpoint: str | None) -> str:
    if not endpoint:
        return "AWS default"
    parsed = urllib.parse.urlparse(endpoint)
    # user:password@host in an endpoint URL is dropped from every message
    return f"{parsed.scheme}://{parsed.hostname}{':' + str(parsed.port) if parsed.port else ''}{parsed.path}"


Location = Path | S3Location


def parse_location(path: str | os.PathLike | S3Location) -> Location:
    """A dataset path or URL to its location: S3Location for `s3://...`, else a Path."""
    if isinstance(path, S3Location):
        return path
    if is_s3(path):
        return S3Location.parse(str(path))
    if str(path).startswith("s3:/"):  # Path("s3://b/p") folds the "//": a URL passed through Path() by mistake
        raise StoreError(f"{path!s}: an S3 URL that lost a '/' (s3:/...); write s3://bucket/prefix")
    return Path(path)


def storage_for(location: Location) -> icechunk.Storage:
    """icechunk storage of a location."""
    if isinstance(location, S3Location):
        return location.storage()
    return icechunk.local_filesystem_storage(str(location))


def dataset_exists(path: str | os.PathLike | S3Location) -> bool:
    """Whether something is at `path`: a folder or file, or an icechunk repository under an S3 prefix."""
    location = parse_location(path)
    if isinstance(location, S3Location):
        location.check_reachable()
        try:
            return icechunk.Repository.exists(location.storage())
        except icechunk.IcechunkError as exc:
            why = location.failure(exc)
            raise StoreError(why or f"{location}: {str(exc).strip().splitlines()[0]}") from None
    return location.exists()
