"""Talks to an S3-compatible server through a real client, boto3 (tests/servers.rs starts
the server):

    python3 s3_check.py ENDPOINT BUCKET ACCESS_KEY SECRET_KEY

Prints one JSON object: what each request got back (the bytes as hex, errors as their S3 code
and HTTP status).
"""

import json
import sys

import boto3
from botocore import UNSIGNED
from botocore.config import Config
from botocore.exceptions import ClientError

endpoint, bucket, access_key, secret_key = sys.argv[1:5]


def no_expect(request, **kwargs):
    # botocore's "Expect: 100-continue" leaves a refused PUT's status on its pooled connection
    # and reads the next response on it as that status (boto/botocore#1863, #3755): a put
    # after the 412 below came back as a bodiless 412 now and then. The header is not signed,
    # so dropping it is safe; each refused request also gets a client (and connections) of its
    # own, as the server closes a connection whose request body it did not read.
    request.headers.pop("Expect", None)


def client(access=access_key, secret=secret_key, unsigned=False):
    config = Config(
        signature_version=UNSIGNED if unsigned else "s3v4",
        s3={"addressing_style": "path"},
        # One attempt: a failure is seen as it happened, not hidden behind a retry.
        retries={"total_max_attempts": 1},
    )
    s3 = boto3.client(
        "s3",
        endpoint_url=endpoint,
        region_name="us-east-1",
        aws_access_key_id=access,
        aws_secret_access_key=secret,
        config=config,
    )
    s3.meta.events.register("before-send.s3", no_expect)
    return s3


def refused(call):
    """The S3 error code and HTTP status of a call expected to fail, or "accepted"."""
    try:
        call()
    except ClientError as e:
        return {
            "code": e.response["Error"].get("Code"),
            "status": e.response["ResponseMetadata"]["HTTPStatusCode"],
        }
    return "accepted"


s3 = client()
key = "jobs/check/blob.bin"
body = bytes(range(256)) * 3
out = {}

s3.head_bucket(Bucket=bucket)
out["buckets"] = [b["Name"] for b in s3.list_buckets()["Buckets"]]
s3.put_object(Bucket=bucket, Key=key, Body=body)
out["get"] = s3.get_object(Bucket=bucket, Key=key)["Body"].read().hex()
out["listed"] = [o["Key"] for o in s3.list_objects_v2(Bucket=bucket).get("Contents", [])]
# Put-if-absent on a key that exists (what object_store's PutMode::Create sends).
out["put_if_absent_existing"] = refused(
    lambda: client().put_object(Bucket=bucket, Key=key, Body=b"other", IfNoneMatch="*")
)
out["put_if_absent_new"] = refused(
    lambda: client().put_object(Bucket=bucket, Key=key + ".new", Body=b"new", IfNoneMatch="*")
)

out["wrong_secret_put"] = refused(
    lambda: client(secret=secret_key + "x").put_object(Bucket=bucket, Key="w", Body=b"w")
)
out["wrong_key_get"] = refused(
    lambda: client(access="not-" + access_key).get_object(Bucket=bucket, Key=key)
)
out["unsigned_get"] = refused(
    lambda: client(unsigned=True).get_object(Bucket=bucket, Key=key)
)
out["unsigned_put"] = refused(
    lambda: client(unsigned=True).put_object(Bucket=bucket, Key="u", Body=b"u")
)
out["missing_bucket"] = refused(lambda: client().head_bucket(Bucket="no-such-bucket"))
# The refused put changed nothing.
out["get_after"] = client().get_object(Bucket=bucket, Key=key)["Body"].read().hex()

print(json.dumps({"body": body.hex(), **out}))
