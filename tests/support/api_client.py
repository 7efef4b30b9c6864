"""Drives the service through a client that openapi-python-client generated from
openapi/openapi.yaml (tests/api_client.rs generates it): only the generated package's own
functions and models, no hand-written HTTP, as a user of the generated client would.

    python3 api_client.py BASE_URL PACKAGE_PARENT_DIR MODEL.ply

Prints one JSON object: what each call got back.
"""

import io
import json
import sys
import time

base_url, package_parent, model_path = sys.argv[1:4]
sys.path.insert(0, package_parent)

from aobake_client import Client  # noqa: E402
from aobake_client.api.jobs import bake_sync, create_job, get_job, get_result  # noqa: E402
from aobake_client.models import (  # noqa: E402
    BakeSyncFilesBody,
    BakeSyncOutput,
    CreateJobFormat,
    JobCreated,
    JobView,
    Method,
    Problem,
    Status,
)
from aobake_client.types import File  # noqa: E402

with open(model_path, "rb") as f:
    model = f.read()

client = Client(base_url=base_url, raise_on_unexpected_status=True, timeout=120.0)
out = {}

# Submit (the file goes as application/octet-stream: its format recognised from its bytes),
# poll, fetch.
created = create_job.sync(
    client=client,
    body=File(payload=io.BytesIO(model), file_name="bunny.ply"),
    method=Method.PAPER,
    points=2000,
)
assert isinstance(created, JobCreated), created
deadline = time.monotonic() + 120
while True:
    view = get_job.sync(client=client, id=str(created.id))
    assert isinstance(view, JobView), view
    if view.status in (Status.SUCCEEDED, Status.FAILED, Status.CANCELLED):
        break
    assert time.monotonic() < deadline, "the job did not finish"
    time.sleep(0.05)
out["job_status"] = view.status.value
out["job_points"] = view.report["points"] if view.report else None
out["job_method"] = view.report["method"] if view.report else None
result = get_result.sync(client=client, id=str(created.id))
assert isinstance(result, File), result
out["job_result_magic"] = result.payload.read()[:4].decode("latin-1")

# Synchronous, as a multipart upload (the part's file name says PLY), with a chosen output.
baked = bake_sync.sync(
    client=client,
    body=BakeSyncFilesBody(file=File(payload=io.BytesIO(model), file_name="bunny.ply")),
    method=Method.PAPER,
    points=1500,
    output=BakeSyncOutput.GLB,
)
assert isinstance(baked, File), baked
out["sync_result_magic"] = baked.payload.read()[:4].decode("latin-1")

# A format named by the `format` parameter, whatever the bytes look like; and a refusal comes
# back as the generated Problem model.
refused = create_job.sync(
    client=client,
    body=File(payload=io.BytesIO(b"not a model")),
    format_=CreateJobFormat.E57,
)
assert isinstance(refused, JobCreated), refused
unknown = create_job.sync(client=client, body=File(payload=io.BytesIO(b"\x89PNG\r\n\x1a\n")))
assert isinstance(unknown, Problem), unknown
out["unknown_status"] = unknown.status
out["unknown_detail"] = unknown.detail

print(json.dumps(out))
