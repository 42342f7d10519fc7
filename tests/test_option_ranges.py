"""Option values (issue 12 item 4): every numeric option has a checked range; a bad value is a usage error
naming the key (exit 2, one line), found before Ray starts. A record's `error` is one line, never a
traceback."""

from __future__ import annotations

import pytest
from test_llm_pipeline import write_corpus
from typer.testing import CliRunner

from schemas.status import Status
from stages.base import MAX_ERROR_CHARS, Stage, error_line, fail
from stages.ground.base import GroundingError
from storage.errors import InputError
from tools.cli import app

runner = CliRunner()
OPENAI = '[grounding]\nbackend = "openai:m"\nbase_url = "http://127.0.0.1:9/v1"\n'
OWL = '[detector]\nbackend = "owlv2:google/owlv2-base-patch16-ensemble"\n'

BAD = [
    (OPENAI + "temperature = nan\n", "temperature"),
    (OPENAI + "temperature = inf\n", "temperature"),
    (OPENAI + "temperature = -0.5\n", "temperature"),
    (OPENAI + "temperature = 2.5\n", "temperature"),
    (OPENAI + "timeout_s = -1\n", "timeout_s"),
    (OPENAI + "timeout_s = 0\n", "timeout_s"),
    (OPENAI + "connect_timeout_s = nan\n", "connect_timeout_s"),
    (OPENAI + "max_concurrency = 0\n", "max_concurrency"),
    (OPENAI + "max_tokens = -5\n", "max_tokens"),
    (OPENAI + "max_retries = -1\n", "max_retries"),
    (OPENAI + "retry_budget = -1\n", "retry_budget"),
    (OPENAI + "backoff_s = inf\n", "backoff_s"),
    (OPENAI + "backoff_max_s = -1\n", "backoff_max_s"),
    (OPENAI + "backoff_s = 10.0\nbackoff_max_s = 1.0\n", "backoff_s"),
    (OPENAI + "max_response_bytes = 0\n", "max_response_bytes"),
    ("[run]\nworkers = 0\n", "workers"),
    ("[run]\nworkers = 100000\n", "workers"),
    ("[run]\nbatch_size = 0\n", "batch_size"),
    ("[run]\nlimit = -1\n", "limit"),
    ("[grounding]\nmax_reprompts = -1\n", "max_reprompts"),
    ("[grounding]\nmax_reprompts = 1000\n", "max_reprompts"),
    (OWL + "threshold = nan\n", "threshold"),
    (OWL + "num_cpus = nan\n", "num_cpus"),
    (OWL + "num_cpus = inf\n", "num_cpus"),
    ('[segmenter]\nbackend = "sam:facebook/sam-vit-base"\n'
     'part_detector = "owlv2:google/owlv2-base-patch16-ensemble"\nmask_threshold = inf\n', "mask_threshold"),
    ('[grasp]\nbackend = "antipodal"\nseed = -1\n', "seed"),
    ('[grasp]\nbackend = "antipodal"\ngripper_width = nan\n', "gripper_width"),
]


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    return write_corpus(tmp_path_factory.mktemp("data"), 1, ["knife"], ["cut"])


@pytest.mark.parametrize(("toml", "key"), BAD, ids=[f"{k}-{i}" for i, (_, k) in enumerate(BAD)])
def test_a_bad_value_is_a_usage_error_naming_the_key(manifest, tmp_path, toml, key):
    cfg = tmp_path / "run.toml"
    cfg.write_text(toml)
    res = runner.invoke(app, ["label", str(manifest), "-o", str(tmp_path / "out"), "-c", str(cfg),
                              "--no-progress"])
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: [") and f"] {key}" in lines[0], res.output
    assert not (tmp_path / "out").exists()


def test_good_edge_values_pass(manifest, tmp_path):
    from pipeline.build import validate_backends
    from pipeline.config import load_config

    cfg = tmp_path / "run.toml"
    cfg.write_text(OPENAI + "temperature = 2.0\nmax_tokens = 0\nmax_retries = 0\nretry_budget = 0\n"
                   "backoff_s = 0.0\nmax_response_bytes = 1024\n[grasp]\nbackend = \"none\"\n")
    validate_backends(load_config(cfg), tmp_path / "out")


ANSI_TRACEBACK = (
    "ray::GrounderActor.ask() (pid=4242, ip=127.0.0.1, actor_id=abc)\n"
    "\x1b[36m\x1b[1m  File \"/x/pipeline/grounder_actor.py\", line 64, in ask\x1b[0m\n"
    "    return self.coalescer.run(key, fn)\n"
    "           ^^^^^^^^^^^^^^^^^^^^^^^^^^^\n"
    "  File \"/x/cache/store.py\", line 10, in get\n"
    "    raise ValueError('store is locked')\n"
    "ValueError: store is locked\n"
    "while reading it"
)


class RayLikeError(Exception):
    """What Ray raises for a failed remote call: the traceback in its text, the task's error as `cause`."""

    def __init__(self, cause: BaseException):
        super().__init__(ANSI_TRACEBACK)
        self.cause = cause


def test_fail_gives_one_line_without_traceback_or_ansi():
    row: dict = {}
    fail(row, RayLikeError(ValueError("store is locked\nwhile reading it")))
    assert row["status"] == Status.ERROR.value
    assert row["error"] == "ValueError: store is locked while reading it"
    row = {}
    fail(row, RuntimeError(ANSI_TRACEBACK))  # a traceback only in the text: its exception line is kept
    assert row["error"] == "RuntimeError: ValueError: store is locked while reading it"
    assert "\x1b" not in row["error"] and "File " not in row["error"]
    row = {}
    fail(row, InputError("bad file\nsecond line"))
    assert row == {"status": "bad_input", "error": "bad file second line"}
    row = {}
    fail(row, ValueError("x" * 100_000))
    assert len(row["error"]) <= MAX_ERROR_CHARS + 40 and "\n" not in row["error"]


def test_fail_unwraps_a_real_ray_task_error():
    import ray.exceptions

    try:
        raise KeyError("prompt")
    except KeyError as exc:
        wrapped = ray.exceptions.RayTaskError("ask", ANSI_TRACEBACK, exc)
    row: dict = {}
    fail(row, wrapped)
    assert row["error"].startswith("KeyError: 'prompt'") and "\n" not in row["error"]


def test_a_stage_failure_is_one_line_in_the_record():
    class Boom(Stage):
        name = "boom"

        def process(self, rows):
            raise RuntimeError(ANSI_TRACEBACK)

    rows = Boom()([{"status": "pending", "item_id": "a"}])
    assert rows[0]["status"] == "error" and "\n" not in rows[0]["error"] and "\x1b" not in rows[0]["error"]
    assert rows[0]["error"].startswith("RuntimeError: ValueError: store is locked")


def test_grounding_errors_are_one_bounded_line():
    exc = GroundingError("part answer unparsed:\n" + "y" * 50_000, raw="r")
    assert "\n" not in str(exc) and len(str(exc)) <= MAX_ERROR_CHARS
    assert error_line("a\x1b[31mred\x1b[0m\n  b ") == "ared b"
