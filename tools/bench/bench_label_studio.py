"""The Label Studio round trip for N tasks (default 200, 480x640 images) against a real server.

Steps timed: `oval export label-studio`; project creation, local-files storage and task import over
the API; one annotation per task that changes its mask (posted over the API, as a reviewer's submit
would); the project export with full predictions; `oval import label-studio`. Server start-up is
reported apart. Needs `make label-studio` (./.ls-venv) or OVAL_LABEL_STUDIO_BIN.

    python tools/bench/bench_label_studio.py [--tasks 200]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_audit import _assets, write_run  # noqa: E402

from schemas.rle import decode_mask  # noqa: E402
from storage.run_folder import read_records  # noqa: E402
from tests.helpers.label_studio import LabelStudioServer, find_binary  # noqa: E402
from tools.export import label_studio_brush as brush  # noqa: E402
from tools.export.label_studio import export_label_studio  # noqa: E402
from tools.review.apply import load_run, write_reviewed  # noqa: E402
from tools.review.label_studio import read_label_studio  # noqa: E402


def _changed(mask: np.ndarray) -> np.ndarray:
    out = mask.copy()
    out[:, : out.shape[1] // 2] = False  # the reviewer erases the left half
    out[10:40, 10:60] = True  # and paints a patch
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", type=int, default=200)
    args = ap.parse_args()
    binary = find_binary()
    if binary is None:
        sys.exit("error: no Label Studio server: run `make label-studio` or set OVAL_LABEL_STUDIO_BIN")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "img").mkdir()
        write_run(root / "run", args.tasks, _assets(root / "img", 50))
        t: dict[str, float] = {}
        t0 = time.perf_counter()
        with LabelStudioServer(binary, root) as ls:
            t["server start (apart)"] = time.perf_counter() - t0
            api = ls.client
            s = time.perf_counter()
            tasks = export_label_studio(root / "run", root / "ls", document_root=root)
            t["oval export label-studio"] = time.perf_counter() - s
            s = time.perf_counter()
            project = api.create_project("bench", (root / "ls" / "label_config.xml").read_text(encoding="utf-8"))
            api.add_local_storage(project, root / "img")
            api.import_tasks(project, tasks)
            on_server = api.tasks(project)
            t["create project + import tasks"] = time.perf_counter() - s
            s = time.perf_counter()
            want = {}
            sent = {(x["data"]["item_id"], x["data"]["task"]): x for x in tasks}
            for task in on_server:  # the server's task list carries no predictions: take them from tasks.json
                result = sent[(task["data"]["item_id"], task["data"]["task"])]["predictions"][0]["result"]
                part = next((r for r in result if r["from_name"] == "part"), None)
                if part is None:
                    continue
                h, w = part["original_height"], part["original_width"]
                mask = _changed(brush.decode(part["value"]["rle"], h, w, "bench"))
                value = {"format": "rle", "rle": brush.encode(mask), "brushlabels": ["part"]}
                api.annotate(task["id"], [{**part, "id": f"b{task['id']}", "origin": "manual", "value": value}])
                want[(task["data"]["item_id"], task["data"]["task"])] = mask
            t[f"annotate {len(want)} tasks (API)"] = time.perf_counter() - s
            s = time.perf_counter()
            (root / "export.json").write_bytes(api.export_json(project))
            t["project export (JSON, full predictions)"] = time.perf_counter() - s
        s = time.perf_counter()
        write_reviewed(
            root / "run", root / "reviewed", load_run(root / "run"), read_label_studio(root / "export.json"), "bench"
        )
        t["oval import label-studio"] = time.perf_counter() - s
        got = {(r["item_id"], r["task"]): r["mask"] for r in read_records(root / "reviewed").to_pylist()}
        exact = sum(np.array_equal(decode_mask(got[k]), m) for k, m in want.items())
        print(f"tasks {len(tasks)}; 480x640 images; corrected masks back pixel-exact: {exact}/{len(want)}")
        total = sum(v for k, v in t.items() if "apart" not in k)
        for k, v in t.items():
            print(f"{k:<44}{v:>9.2f} s")
        print(
            f"{'round trip total (server start excluded)':<44}{total:>9.2f} s"
            f"  ({1000 * total / len(tasks):.0f} ms/task)"
        )
        print(json.dumps({"tasks": len(tasks), "total_s": round(total, 2), "exact": exact}))


if __name__ == "__main__":
    main()
