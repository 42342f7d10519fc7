"""Shipped presets (`--preset oval-prompt`, `--preset vlpart`) and the `oval presets` command."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from pipeline.config import ConfigError, load_config
from pipeline.presets import list_presets, load_preset, preset_text
from stages.context import RunContext
from stages.detect.base import DETECTORS
from stages.segment.base import SEGMENTERS
from tools.cli import app


def test_presets_are_listed_with_their_checkpoints():
    listed = {name: (desc, ckpts) for name, desc, ckpts in list_presets()}
    assert set(listed) >= {"oval-prompt", "vlpart"}
    desc, ckpts = listed["oval-prompt"]
    assert "OWLv2" in desc and "SAM" in desc
    assert any("google/owlv2-base-patch16-ensemble" in c for c in ckpts)
    assert any("facebook/sam-vit-base" in c for c in ckpts)
    assert any("VLPart" in c for c in listed["vlpart"][1])


def test_oval_prompt_preset_is_the_papers_configuration():
    cfg = load_config(None, base=load_preset("oval-prompt"))
    assert cfg.detector.backend == "owlv2:google/owlv2-base-patch16-ensemble"
    assert cfg.detector.options["threshold"] == 0.5
    assert cfg.segmenter.backend == "sam:facebook/sam-vit-base"
    assert cfg.grounding.backend == "openai:gpt-4o"
    assert cfg.grounding.options["temperature"] == 0.0
    assert cfg.grounding.mode == "full" and cfg.grounding.max_reprompts >= 1
    # The backends construct from it (cheap: nothing is downloaded before setup()).
    det = DETECTORS.create(cfg.detector.backend, **cfg.detector.options)
    assert det.threshold == 0.5
    context = RunContext(detector=cfg.detector.backend, detector_options=cfg.detector.options,
                         make_detector=DETECTORS.create)
    seg = SEGMENTERS.create(cfg.segmenter.backend, context=context)
    assert seg.part_detector.spec == det.spec and seg.part_detector.threshold == 0.5


def test_a_run_config_overrides_a_preset(tmp_path):
    run = tmp_path / "run.toml"
    run.write_text('[detector]\nthreshold = 0.3\n[segmenter]\nbackend = "clipseg:CIDAS/clipseg-rd64-refined"\n')
    cfg = load_config(run, base=load_preset("oval-prompt"))
    assert cfg.detector.options["threshold"] == 0.3
    assert cfg.detector.backend.startswith("owlv2:")
    assert cfg.segmenter.backend.startswith("clipseg:")


def test_vlpart_preset_uses_vlpart_for_objects_and_parts():
    cfg = load_config(None, base=load_preset("vlpart"))
    assert cfg.detector.backend.startswith("vlpart:") and cfg.segmenter.backend.startswith("vlpart:")
    assert "swinbase_cascade_lvis_paco_pascalpart_partimagenet_in" in cfg.segmenter.backend


def test_unknown_preset_names_the_shipped_ones():
    with pytest.raises(ConfigError, match="unknown preset 'nope'.*oval-prompt"):
        load_preset("nope")


def test_presets_command_lists_and_prints_a_loadable_run_toml(tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["presets"])
    assert res.exit_code == 0, res.output
    assert "oval-prompt:" in res.output and "facebook/sam-vit-base" in res.output and "vlpart:" in res.output
    res = runner.invoke(app, ["presets", "oval-prompt"])
    assert res.exit_code == 0
    assert res.output == preset_text("oval-prompt")
    path = tmp_path / "run.toml"
    path.write_text(res.output)
    assert load_config(path).segmenter.backend == "sam:facebook/sam-vit-base"
    res = runner.invoke(app, ["presets", "nope"])
    assert res.exit_code == 2 and "unknown preset" in res.output
