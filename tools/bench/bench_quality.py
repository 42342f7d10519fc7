"""How well quality.score ranks wrong labels first, and what the whole-object check recovers and costs.

Runs `oval label` on `oval synth umd` data twice with the faulty segmenter plugin
(tests/helpers/faulty_segmenter.py: correct, whole-object, speckled, tiny and spilling masks, chosen by a
hash of item and task, every mask scored 1.0): once with the whole-object check (`mode = "full"`), once
without (`mode = "no_whole_object_check"`). From the records and the ground-truth label maps it prints:

  AUC        ROC AUC with which a low quality.score separates records whose mask has IoU < 0.5 with the truth
             from the rest (records with a mask; mask_score is 1.0 for all), and per fault kind the share
             flagged, the share wrong and the mean score
  recovery   of the records given a whole-object mask for their first part name, the share whose final mask
             is the true part (IoU >= 0.5), with and without the check
  cost       segmenter requests per record: whole-object requests, part requests, and the extra requests
             (object + re-prompted names) over the run without the check

    .venv/bin/python tools/bench/bench_quality.py [--scenes 200] [--workers 2] [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from schemas.rle import decode_mask  # noqa: E402
from schemas.vocab import UMD_AFFORDANCE_IDS  # noqa: E402
from storage.datafiles import load_label  # noqa: E402
from storage.run_folder import read_records  # noqa: E402
from tests.helpers.faulty_segmenter import FAULTS, fault_of  # noqa: E402

PLUGIN = "tests.helpers.faulty_segmenter:0"
COLUMNS = ["item_id", "task", "label_path", "object_label", "mask", "object_mask", "parts_tried", "quality", "status"]


def roc_auc(scores: np.ndarray, wrong: np.ndarray) -> float:
    """P(a wrong record scores below a right one), ties counting half (Mann-Whitney U)."""
    bad, good = scores[wrong], scores[~wrong]
    if len(bad) == 0 or len(good) == 0:
        return float("nan")
    order = np.argsort(np.concatenate([bad, good]), kind="mergesort")
    allv = np.concatenate([bad, good])[order]
    ranks = np.empty(len(allv))
    i = 0
    while i < len(allv):  # average ranks over ties
        j = i
        while j + 1 < len(allv) and allv[j + 1] == allv[i]:
            j += 1
        ranks[i: j + 1] = (i + j) / 2 + 1
        i = j + 1
    r = np.empty(len(allv))
    r[order] = ranks
    u_good = r[len(bad):].sum() - len(good) * (len(good) + 1) / 2
    return float(u_good / (len(bad) * len(good)))


def truth_iou(rec: dict[str, Any]) -> float:
    truth = load_label(rec["label_path"]) == UMD_AFFORDANCE_IDS[rec["task"]]
    mask = decode_mask(rec["mask"])
    union = int((truth | mask).sum())
    return int((truth & mask).sum()) / union if union else 0.0


def figures(records: list[dict[str, Any]], seed: int = 0) -> dict[str, Any]:
    """The ranking figures of one run's records (those with a mask)."""
    masked = [r for r in records if r["mask"] is not None]
    scores = np.array([r["quality"]["score"] for r in masked], dtype=np.float64)
    ious = np.array([truth_iou(r) for r in masked])
    wrong = ious < 0.5
    kinds: dict[str, dict[str, Any]] = {}
    by_kind: dict[str, list[int]] = defaultdict(list)
    for i, r in enumerate(masked):
        by_kind[fault_of(r["item_id"], r["task"], seed)].append(i)
    for kind in FAULTS:
        idx = by_kind.get(kind, [])
        flags = Counter(f for i in idx for f in masked[i]["quality"]["flags"])
        kinds[kind] = {
            "records": len(idx),
            "flagged": float(np.mean([bool(set(masked[i]["quality"]["flags"]) - {"reprompted"}) for i in idx]))
            if idx else float("nan"),
            "wrong": float(wrong[idx].mean()) if idx else float("nan"),
            "mean_score": float(scores[idx].mean()) if idx else float("nan"),
            "flags": dict(flags.most_common()),
        }
    whole = by_kind.get("whole_object", [])
    return {
        "records": len(records), "masked": len(masked), "wrong": int(wrong.sum()),
        "auc": roc_auc(scores, wrong), "kinds": kinds,
        "whole_object_recovered": float((ious[whole] >= 0.5).mean()) if whole else float("nan"),
    }


def requests(records: list[dict[str, Any]]) -> dict[str, float]:
    """Segmenter requests per record: part names asked, and whole-object requests (one per item and object)."""
    n = max(len(records), 1)
    parts = sum(len(r["parts_tried"] or []) for r in records)
    objects = len({(r["item_id"], r["object_label"]) for r in records if r["object_mask"] is not None})
    return {"part": parts / n, "object": objects / n}


def label(manifest: Path, out: Path, mode: str, workers: int) -> list[dict[str, Any]]:
    config = out.with_suffix(".toml")
    config.write_text(f'[segmenter]\nbackend = "{PLUGIN}"\n[grounding]\nmode = "{mode}"\n'
                      '[grasp]\nbackend = "none"\n[run]\nprogress = false\n')
    cmd = [sys.executable, "-m", "tools.cli", "label", str(manifest), "-o", str(out), "-c", str(config),
           "--workers", str(workers)]
    subprocess.run(cmd, cwd=ROOT, check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    return read_records(out, COLUMNS).to_pylist()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--keep", type=Path, default=None, help="work in DIR and keep it")
    args = ap.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="bench_quality_"))
    work.mkdir(parents=True, exist_ok=True)
    oval = [sys.executable, "-m", "tools.cli"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    root, manifest = work / "umd", work / "manifest.parquet"
    if not manifest.exists():
        subprocess.run([*oval, "synth", "umd", str(root), "-n", str(args.scenes)], cwd=ROOT, check=True, env=env)
        subprocess.run([*oval, "manifest", "umd", str(root), "-o", str(manifest)], cwd=ROOT, check=True, env=env)
    full = label(manifest, work / "full", "full", args.workers)
    plain = label(manifest, work / "no_check", "no_whole_object_check", args.workers)
    f, p = figures(full), figures(plain)
    rf, rp = requests(full), requests(plain)
    print(f"records {f['records']} (with a mask {f['masked']}, wrong {f['wrong']}); scenes {args.scenes}")
    print(f"AUC of quality.score (IoU < 0.5 = wrong, mask_score constant): {f['auc']:.3f} with the check, "
          f"{p['auc']:.3f} without")
    print(f"{'fault':<14}{'records':>8}{'flagged':>9}{'wrong':>8}{'score':>8}  flags")
    for kind, k in f["kinds"].items():
        print(f"{kind:<14}{k['records']:>8}{k['flagged']:>9.2f}{k['wrong']:>8.2f}{k['mean_score']:>8.2f}  {k['flags']}")
    print(f"whole-object masks turned into the true part: {f['whole_object_recovered']:.1%} with the check, "
          f"{p['whole_object_recovered']:.1%} without")
    extra = rf["object"] + rf["part"] - rp["part"]
    print(f"segmenter requests per record: with the check {rf['part']:.3f} part + {rf['object']:.3f} object; "
          f"without {rp['part']:.3f} part + {rp['object']:.3f} object; the check's extra over no object mask at "
          f"all: {extra:.3f} (object {rf['object']:.3f} + re-prompted names {rf['part'] - rp['part']:.3f})")


if __name__ == "__main__":
    main()
