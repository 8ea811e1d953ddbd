"""The few plain objects a dataset keeps beside its icechunk repository on S3 (tag messages), and its size.

icechunk 1.1 has no API for objects of one's own or for the bytes a repository holds, so these go through boto3,
with the same endpoint and credentials from the environment (store/location.py)."""

from __future__ import annotations

from contactart_data.errors import StoreError
from contactart_data.store.location import S3Location


def client(location: S3Location):
    """A boto3 S3 client for the location's endpoint (path-style addressing for a custom endpoint)."""
    try:
        import boto3
        from botocore.config import Config
    except ImportError:  # pragma: no cover - boto3 is a dependency
        raise StoreError(f"{location}: boto3 is needed for S3 datasets (pip install boto3)") from None
    endpoint = location.endpoint()
    return boto3.client(
        "s3",
        endpoint_url=endpoint,
        region_name=location.region(),
        aws_access_key_id=location.get("AWS_ACCESS_KEY_ID"),
        aws_secret_access_key=location.get("AWS_SECRET_ACCESS_KEY"),
        aws_session_token=location.get("AWS_SESSION_TOKEN"),
        config=Config(s3={"addressing_style": "path" if endpoint else "auto"},
                      retries={"max_attempts": 3, "mode": "standard"}),
    )


def _key(location: S3Location, name: str) -> str:
    return f"{location.prefix}/{name}" if location.prefix else name


def _failure(location: S3Location, exc: Exception) -> StoreError:
    from botocore.exceptions import ClientError

    code = exc.response.get("Error", {}).get("Code", "") if isinstance(exc, ClientError) else type(exc).__name__
    why = location.failure(Exception(f"unhandled error ({code})"))
    return StoreError(why or f"{location}: S3 request failed ({code})")


def put_text(location: S3Location, name: str, text: str) -> None:
    """Write a small text object beside the repository (one PUT: atomic on S3)."""
    try:
        client(location).put_object(Bucket=location.bucket, Key=_key(location, name), Body=text.encode())
    except Exception as exc:  # botocore's errors: one line naming the URL, never the credentials
        raise _failure(location, exc) from None


def get_text(location: S3Location, name: str) -> str | None:
    """A text object beside the repository, or None when it is absent."""
    from botocore.exceptions import ClientError

    try:
        body = client(location).get_object(Bucket=location.bucket, Key=_key(location, name))["Body"].read()
    except ClientError as exc:
        if exc.response.get("Error", {}).get("Code") in ("NoSuchKey", "404"):
            return None
        raise _failure(location, exc) from None
    except Exception as exc:
        raise _failure(location, exc) from None
    return body.decode()


def prefix_bytes(location: S3Location) -> int:
    """Bytes of every object under the location's prefix."""
    total = 0
    prefix = f"{location.prefix}/" if location.prefix else ""
    try:
        for page in client(location).get_paginator("list_objects_v2").paginate(Bucket=location.bucket, Prefix=prefix):
            total += sum(int(obj["Size"]) for obj in page.get("Contents", []))
    except Exception as exc:
        raise _failure(location, exc) from None
    return total
