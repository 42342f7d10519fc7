"""run.toml: sections, overrides, and errors that name the key."""

from __future__ import annotations

import pytest

from pipeline.build import validate_backends
from pipeline.config import ConfigError, load_config
from storage.errors import SpecError


def _write(tmp_path, text):
    path = tmp_path / "run.toml"
    path.write_text(text)
    return path


def test_file_then_flags(tmp_path):
    path = _write(tmp_path, '[run]\nworkers = 3\n[grounding]\nbackend = "table:builtin"\nmax_reprompts = 4\n'
                            '[segmenter]\nbackend = "gt"\n')
    cfg = load_config(path, {"run": {"workers": 5}})
    assert cfg.run.workers == 5 and cfg.grounding.max_reprompts == 4 and cfg.segmenter.backend == "gt"


def test_preset_is_the_base_that_the_file_overrides(tmp_path):
    path = _write(tmp_path, "[run]\nworkers = 3\n")
    cfg = load_config(path, base={"run": {"workers": 1, "limit": 7}})
    assert cfg.run.workers == 3 and cfg.run.limit == 7


@pytest.mark.parametrize(
    "text, message",
    [
        ("[run]\nworkerz = 2\n", "[run] unknown key 'workerz'"),
        ("[runn]\nworkers = 2\n", "unknown section [runn]"),
        ("[run]\nworkers = 0\n", "[run] workers: bad value 0"),
        ('[run]\nworkers = "two"\n', "[run] workers: expected int"),
        ('[grounding]\nmode = "sometimes"\n', "[grounding] mode: bad value 'sometimes'"),
        ("[run\n", "run.toml"),
    ],
)
def test_bad_keys_and_values_are_named(tmp_path, text, message):
    with pytest.raises(ConfigError) as info:
        load_config(_write(tmp_path, text))
    assert message in str(info.value)


def test_unknown_backend_option_is_named_by_the_backend(tmp_path):
    cfg = load_config(_write(tmp_path, '[segmenter]\nbackend = "gt"\ncolour = 1\n[grasp]\nbackend = "none"\n'))
    with pytest.raises(SpecError, match=r"\[segmenter\] unknown key 'colour'"):
        validate_backends(cfg, tmp_path / "out")


def test_unknown_backend_name_lists_the_known_ones(tmp_path):
    cfg = load_config(None, {"detector": {"backend": "yolo:v8"}, "grasp": {"backend": "none"}})
    with pytest.raises(SpecError, match=r"unknown detector backend 'yolo'.*known: .*gt"):
        validate_backends(cfg, tmp_path / "out")


def test_bad_stage_batch_size_is_named(tmp_path):
    cfg = load_config(None, {"detector": {"backend": "gt", "batch_size": 0}, "grasp": {"backend": "none"}})
    with pytest.raises(SpecError, match=r"\[detector\] batch_size"):
        validate_backends(cfg, tmp_path / "out")


def test_changing_the_backend_drops_the_earlier_backends_options(tmp_path):
    preset = {"grounding": {"backend": "openai:gpt-4o", "temperature": 0.0, "base_url": "http://127.0.0.1:9"}}
    cfg = load_config(None, {"grounding": {"backend": "table:builtin"}}, base=preset)
    assert cfg.grounding.backend == "table:builtin" and cfg.grounding.options == {}
    kept = load_config(None, {"grounding": {"backend": "openai:gpt-4o-mini"}}, base=preset)
    assert kept.grounding.options["temperature"] == 0.0  # same backend, other model: options stay


def test_run_json_config_never_holds_a_base_url():
    from pipeline.config import redacted

    cfg = load_config(None, {"grounding": {"backend": "openai:m", "base_url": "http://user:pw@127.0.0.1:9/v1"}})
    data = redacted(cfg)
    assert data["grounding"]["options"]["base_url"] == "<redacted>"
    assert "pw@" not in str(data)


def test_a_backend_error_raised_inside_a_ray_actor_is_one_usage_error():
    from pipeline.run import usage_error_in

    class RayTaskError(SpecError):  # the shape of Ray's task error: a subclass of its cause, Ray's text as its own
        def __init__(self, cause):
            super().__init__("ray::MapWorker.submit() (pid=1) Traceback ...")
            self.cause = cause

    found = usage_error_in(RayTaskError(SpecError("[detector] cannot load Owlv2Processor from 'x'")))
    assert isinstance(found, SpecError) and str(found) == "[detector] cannot load Owlv2Processor from 'x'"
    wrapped = RuntimeError("outer")
    wrapped.__cause__ = SpecError("[segmenter] bad")
    assert str(usage_error_in(wrapped)) == "[segmenter] bad"
    assert usage_error_in(RuntimeError("unrelated")) is None


def test_relative_paths_in_specs_become_absolute_for_the_actors(tmp_path):
    from pipeline.config import with_absolute_paths

    (tmp_path / "t.toml").write_text("")
    (tmp_path / "ckpt").mkdir()
    cfg = load_config(None, {"grounding": {"backend": "table:t.toml", "store": "st"},
                             "detector": {"backend": "owlv2:ckpt"}, "segmenter": {"backend": "sam:org/hub-id"}})
    cfg = with_absolute_paths(cfg, tmp_path)
    assert cfg.grounding.backend == f"table:{tmp_path / 't.toml'}"
    assert cfg.detector.backend == f"owlv2:{tmp_path / 'ckpt'}"
    assert cfg.segmenter.backend == "sam:org/hub-id"  # a hub id that is no local path stays as it is
    assert cfg.grounding.options["store"] == str(tmp_path / "st")
