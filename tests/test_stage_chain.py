"""The stages declared once: the chain's column contracts, the run context, the one grounder cache, and a
backend that cannot load reaching the driver as one usage error."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import pytest

from manifests.io import read_manifest
from pipeline.actors import StageActor
from pipeline.build import backend_specs, build_stage, run_context, stage_names, validate_backends
from pipeline.chain import BY_NAME, CHAIN, check_chain, enabled_stages
from pipeline.config import load_config
from schemas.record import BACKENDS_STRUCT, STAGES, new_record, records_table
from schemas.status import Status
from stages.base import EVERY_STAGE_WRITES, Stage
from stages.context import RunContext
from stages.ground.base import GroundingError, ObjectChoice, PartChoice
from stages.ground.cached import CachedGrounder
from stages.registry import Registry
from storage.errors import SpecError
from tests.helpers.umd_data import make_umd

OFFLINE = {"detector": {"backend": "gt"}, "segmenter": {"backend": "gt"}, "grounding": {"backend": "table:builtin"},
           "grasp": {"backend": "antipodal"}, "run": {"batch_size": 4, "progress": False}}


def test_records_table_rejects_an_unknown_key_by_name():
    rec = new_record({"item_id": "a", "rgb_path": "/a.png"}, "grasp")
    assert records_table([rec]).num_rows == 1
    bad = {**rec, "mask_scroe": 0.5}
    with pytest.raises(ValueError, match=r"record 1 \(item 'a'\): unknown column 'mask_scroe'"):
        records_table([rec, bad])


def test_the_chain_is_the_schemas_stages_and_backends():
    assert tuple(d.name for d in CHAIN) == STAGES
    cfg = load_config(None, OFFLINE)
    assert stage_names(cfg) == ["detect", "ground", "segment", "grasp", "quality"]
    assert stage_names(load_config(None, {**OFFLINE, "grasp": {"backend": "none"}})) == ["detect", "ground", "segment",
                                                                                        "quality"]
    assert list(backend_specs(cfg)) == BACKENDS_STRUCT.names
    assert backend_specs(cfg)["grounding"] == "table:builtin" and backend_specs(cfg)["grasp"] == "antipodal"


def test_a_stage_reading_what_no_earlier_stage_writes_is_refused():
    check_chain(list(CHAIN))
    with pytest.raises(SpecError, match=r"stage 'grasp' reads 'mask', which neither the manifest nor an earlier "
                                        r"stage \(detect, ground\) writes"):
        check_chain([BY_NAME["detect"], BY_NAME["ground"], BY_NAME["grasp"]])

    class Typo(Stage):
        name = "typo"
        writes = ("mask_scroe",)

    with pytest.raises(SpecError, match="writes 'mask_scroe', which is not a record column"):
        check_chain([BY_NAME["detect"], replace(BY_NAME["ground"], name="typo", stage=Typo)])


def test_each_stage_writes_only_the_columns_it_declares(tmp_path):
    """The contracts are true: run the offline stages in-process and diff every record between stages."""
    _, manifest = make_umd(tmp_path / "umd", scenes=3, seed=1)
    cfg = load_config(None, OFFLINE)
    out = tmp_path / "out"
    validate_backends(cfg, out)
    rows = read_manifest(manifest).to_pylist()
    for decl in enabled_stages(cfg):
        stage = build_stage(decl.name, cfg, out)
        stage.setup()
        before = [dict(r) for r in rows] if decl.name != "detect" else None
        rows = stage(rows)
        stage.close()
        allowed = set(decl.stage.writes) | set(EVERY_STAGE_WRITES)
        if before is None:
            assert rows and all(set(r) <= set(new_record({}, "t")) for r in rows)
            continue
        changed = {k for b, r in zip(before, rows, strict=True) for k in r if r[k] != b.get(k)}
        assert changed and changed <= allowed, (decl.name, changed - allowed)
    assert {r["status"] for r in rows} <= {Status.PENDING.value, Status.NO_GRASP.value}
    assert records_table(rows).num_rows == len(rows)


def test_the_context_reaches_only_factories_that_ask_for_it():
    reg: Registry = Registry("thing")
    seen = {}

    @reg.register("new")
    def make_new(arg, *, context=None, **options):
        seen["new"] = (context, options)
        return "new"

    @reg.register("old")
    def make_old(arg, **options):  # an older plugin: **options must not swallow the context
        seen["old"] = options
        return "old"

    ctx = RunContext(detector="gt")
    assert reg.create("new:x", context=ctx, a=1) == "new" and seen["new"] == (ctx, {"a": 1})
    assert reg.create("old:x", context=ctx, a=1) == "old" and seen["old"] == {"a": 1}


def test_the_run_context_holds_the_runs_detector_and_store(tmp_path):
    cfg = load_config(None, {"detector": {"backend": "gt", "threshold": 0.3}})
    ctx = run_context(cfg, tmp_path)
    assert ctx.detector == "gt" and ctx.detector_options == {"threshold": 0.3}
    assert ctx.prompt_store == tmp_path / "prompt-store" and ctx.run_folder == tmp_path
    assert ctx.build_detector("gt").spec == "gt"
    with pytest.raises(SpecError, match="needs a run context that can build detectors"):
        RunContext().build_detector("owlv2:x")


class _Counting:
    """A grounder backend that counts how often each question reaches it."""

    spec = source = "counting"

    def __init__(self, fail: Status | None = None, slow: threading.Event | None = None):
        self.calls: list[tuple] = []
        self.fail, self.slow = fail, slow

    def setup(self):
        pass

    def close(self):
        pass

    def info(self):
        return {}

    def canonical_key(self, method, args):
        return (method, *sorted(args[1])) if method == "choose_objects" else (method, *args)

    def choose_objects(self, task, objects):
        self.calls.append(("choose_objects", task, tuple(objects)))
        if self.slow is not None:
            self.slow.wait(5)
        if self.fail is not None:
            raise GroundingError("no", self.fail, "raw")
        return ObjectChoice(sorted(objects)[:1], "r", ["k"])

    def choose_part(self, task, object_name):
        self.calls.append(("choose_part", task, object_name))
        return PartChoice(["handle"], "r", ["k"])

    def alternatives(self, task, object_name, tried):
        return PartChoice([], "", [])


def test_the_cache_asks_each_question_once_and_returns_copies():
    backend = _Counting()
    g = CachedGrounder(backend)
    a = g.choose_objects("cut", ["mug", "knife"])
    a.objects.append("mutated")
    assert g.choose_objects("cut", ["mug", "knife"]).objects == ["knife"]
    assert g.choose_objects("cut", ["knife", "mug"]).objects == ["knife"]  # same canonical question
    assert len(backend.calls) == 1 and g.memo_hits == 2 and g.questions == 3
    g.prefetch([("choose_part", ("grasp", "mug")), ("choose_part", ("grasp", "mug")), ("choose_objects",
                                                                                      ("cut", ["mug", "knife"]))])
    assert len(backend.calls) == 2 and g.choose_part("grasp", "mug").parts == ["handle"] and len(backend.calls) == 2
    with pytest.raises(ValueError, match="unknown grounder method 'setup'"):
        g.prefetch([("setup", ())])
    with pytest.raises(ValueError, match="unknown grounder method"):
        g.ask("__init__", ())


def test_the_cache_keeps_unreadable_answers_but_not_server_failures():
    unparsed = _Counting(fail=Status.LLM_UNPARSED)
    g = CachedGrounder(unparsed)
    for _ in range(2):
        with pytest.raises(GroundingError):
            g.choose_objects("cut", ["knife"])
    assert len(unparsed.calls) == 1
    failing = _Counting(fail=Status.LLM_ERROR)
    g = CachedGrounder(failing)
    for _ in range(2):
        with pytest.raises(GroundingError):
            g.choose_objects("cut", ["knife"])
    assert len(failing.calls) == 2


def test_concurrent_identical_questions_reach_the_backend_once():
    gate = threading.Event()
    backend = _Counting(slow=gate)
    g = CachedGrounder(backend)
    out = []
    threads = [threading.Thread(target=lambda: out.append(g.choose_objects("cut", ["knife"]))) for _ in range(5)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 5
    while g.coalesced < 4 and time.monotonic() < deadline:  # the first caller is held at the gate
        time.sleep(0.01)
    gate.set()
    for t in threads:
        t.join()
    assert len(backend.calls) == 1 and [c.objects for c in out] == [["knife"]] * 5 and g.coalesced == 4


def test_a_stage_whose_backend_cannot_load_raises_the_spec_error_on_its_first_batch():
    class CannotLoad(Stage):
        def setup(self):
            raise SpecError("[segmenter] cannot load 'x'")

    actor = StageActor([CannotLoad])  # constructing does not raise: Ray would only say the actor died
    with pytest.raises(SpecError, match="cannot load 'x'"):
        actor(records_table([]))


def test_a_backend_that_cannot_load_in_a_ray_actor_is_one_usage_error(tmp_path, ray_local):
    from pipeline.run import label

    _, manifest = make_umd(tmp_path / "umd", scenes=2, seed=2)
    cfg = load_config(None, {**OFFLINE, "segmenter": {"backend": "tests.helpers.failing_segmenter:ckpt"},
                             "grasp": {"backend": "none"}})
    with pytest.raises(SpecError) as info:
        label(manifest, tmp_path / "out", cfg)
    assert str(info.value) == "[segmenter] cannot load 'ckpt'"
