"""The Label Studio round trip against a real Label Studio server (one per module, on 127.0.0.1).

`make label-studio` installs the server into ./.ls-venv (its own venv); OVAL_LABEL_STUDIO_BIN names
another binary. Selected by `-m labelstudio`.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path

import numpy as np
import pytest
from test_audit_records import H, W, write_run
from typer.testing import CliRunner

from schemas.rle import decode_mask
from storage.run_folder import read_records
from tests.helpers.label_studio import LabelStudioServer, find_binary
from tools.cli import app
from tools.export import label_studio_brush as brush
from tools.export.label_studio import LABEL_CONFIG, export_label_studio

# The server takes ~30 s to start on a quiet machine, minutes on a loaded one.
pytestmark = [pytest.mark.labelstudio, pytest.mark.timeout(1200)]

BINARY = find_binary()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):
    if BINARY is None:
        why = "no Label Studio server: run `make label-studio` (makes ./.ls-venv) or set OVAL_LABEL_STUDIO_BIN"
        if os.environ.get("CI"):
            pytest.fail(why)  # `make test` installs it: in CI a missing server is a broken install, not a skip
        pytest.skip(why)
    root = tmp_path_factory.mktemp("ls-root")
    with LabelStudioServer(BINARY, root) as ls:
        yield ls


def _brush_result(mask: np.ndarray) -> dict:
    h, w = mask.shape
    return {
        "id": uuid.uuid4().hex[:10],
        "from_name": "part",
        "to_name": "image",
        "type": "brushlabels",
        "origin": "manual",
        "original_width": w,
        "original_height": h,
        "image_rotation": 0,
        "value": {"format": "rle", "rle": brush.encode(mask), "brushlabels": ["part"]},
    }


def test_round_trip_through_label_studio(server: LabelStudioServer) -> None:
    root = server.document_root
    out, rows = write_run(root / "corpus")
    tasks = export_label_studio(out, root / "ls", document_root=root)
    api = server.client
    project = api.create_project("oval review", (root / "ls" / "label_config.xml").read_text(encoding="utf-8"))
    assert LABEL_CONFIG.strip() in api.get(f"/api/projects/{project}").json()["label_config"]
    api.add_local_storage(project, root / "corpus" / "images")
    imported = api.import_tasks(project, json.loads((root / "ls" / "tasks.json").read_text(encoding="utf-8")))
    assert imported["task_count"] == len(tasks) and imported["prediction_count"] == len(tasks)
    on_server = api.tasks(project)
    assert len(on_server) == len(tasks)
    # The server serves the images the tasks name (local-files storage under the document root).
    first = next(t for t in on_server if Path(rows[0]["rgb_path"]).name in t["data"]["image"])
    img = api.get(first["data"]["image"])
    assert img.status_code == 200 and img.content == Path(rows[0]["rgb_path"]).read_bytes()

    ok = [t for t in on_server if t["data"]["status"] == "ok"]
    fixed, rejected = ok[0], ok[1]
    new_mask = np.zeros((H, W), bool)
    new_mask[15:70, 30:95] = True
    new_mask[40:45, 60:120] = True
    api.annotate(fixed["id"], [_brush_result(new_mask)])
    reject = {"id": "r1", "from_name": "review", "to_name": "image", "type": "choices"}
    note = {"id": "n1", "from_name": "note", "to_name": "image", "type": "textarea"}
    api.annotate(
        rejected["id"],
        [{**reject, "value": {"choices": ["reject"]}}, {**note, "value": {"text": ["the whole mug"]}}],
    )

    export = api.export_json(project)
    path = root / "project-export.json"
    path.write_bytes(export)
    listed = json.loads(export)
    assert len(listed) == len(tasks)
    assert all(isinstance(p, dict) and p["result"] for t in listed for p in t["predictions"] if t["data"]["part"])

    dest = root / "reviewed"
    res = CliRunner().invoke(app, ["import", "label-studio", str(path), "--run", str(out), "-o", str(dest)])
    assert res.exit_code == 0, res.output
    got = {(r["item_id"], r["task"]): r for r in read_records(dest).to_pylist()}
    key = lambda t: (t["data"]["item_id"], t["data"]["task"])  # noqa: E731
    f = got[key(fixed)]
    assert f["status"] == "ok" and np.array_equal(decode_mask(f["mask"]), new_mask)  # pixel-exact
    assert f["review"]["source"] == "label-studio" and f["review"]["decision"] == "corrected"
    assert f["review"]["annotator"] == "reviewer@example.com" and f["review"]["time"]
    r = got[key(rejected)]
    assert r["status"] == "rejected" and r["review"]["note"] == "the whole mug"
    rest = [v for k, v in got.items() if k not in (key(fixed), key(rejected))]
    assert all(v["review"]["source"] == "none" for v in rest) and len(rest) == len(rows) - 2
