#!/usr/bin/env bash
# The demo behind `make demo`: synthesize a small UMD-layout sample, build its manifest, label it with the
# offline backends (dataset annotations + the hand-written grounding table: no model output is shown as a
# label), write the audit report, and print where everything is.
set -euo pipefail
out=${1:-demo-out}
oval=.venv/bin/oval
if [ -e "$out" ]; then
  if [ -f "$out/.oval-demo" ]; then rm -rf "$out"; else echo "error: $out exists and is not a demo output" >&2; exit 2; fi
fi
mkdir -p "$out" && touch "$out/.oval-demo"
$oval synth umd "$out/umd" --scenes 16 --seed 0
$oval manifest umd "$out/umd" --split category --subset all -o "$out/manifest.parquet"
status=0
$oval label "$out/manifest.parquet" -o "$out/run" --detector gt --segmenter gt --grounding table:builtin || status=$?
if [ "$status" -gt 1 ]; then exit "$status"; fi
$oval audit "$out/run" -o "$out/report"
echo
echo "records: $out/run/records/   summary: $out/run/run.json"
echo "report:  $(cd "$out/report" && pwd)/index.html"
