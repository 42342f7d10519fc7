"""Bringing a review back: Label Studio exports, edited COCO files and the audit page's decisions.jsonl
become a new run folder (REVIEWED) with the same record schema; the reviewed run (OUT) is never modified."""
