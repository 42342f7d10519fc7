"""Building the stages of a run from its config (plain Python: used inside each Ray actor)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from pipeline.config import RunConfig, grasp_enabled
from stages.base import Stage
from stages.detect.base import DETECTORS
from stages.detect.stage import DetectStage
from stages.grasp.base import GRASP_PLANNERS
from stages.grasp.stage import GraspStage
from stages.ground.base import GROUNDERS, Grounder
from stages.ground.stage import GroundStage
from stages.segment.base import SEGMENTERS
from stages.segment.stage import SegmentStage
from storage.datafiles import set_max_image_pixels
from storage.errors import SpecError
from storage.run_folder import RunFolder

_SECTION_OF = {"detect": "detector", "ground": "grounding", "segment": "segmenter", "grasp": "grasp"}


def section_of(config: RunConfig, stage: str) -> Any:
    """The config section of a stage ("segment" -> [segmenter])."""
    return getattr(config, _SECTION_OF[stage])


def stage_names(config: RunConfig) -> list[str]:
    names = ["detect", "ground", "segment"]
    return [*names, "grasp"] if grasp_enabled(config) else names


def backend_specs(config: RunConfig) -> dict[str, str]:
    return {
        "detector": config.detector.backend,
        "segmenter": config.segmenter.backend,
        "grounding": "none (vlm_only)" if config.grounding.mode == "vlm_only" else config.grounding.backend,
        "grasp": config.grasp.backend if grasp_enabled(config) else "none",
    }


def grounder_options(config: RunConfig, out: Path) -> dict[str, Any]:
    """The grounding backend's options (`batch_size` is the ground stage's, not the backend's)."""
    options = {k: v for k, v in config.grounding.options.items() if k != "batch_size"}
    return {**options, "default_store": str(RunFolder(out).prompt_store)}


def uses_grounder(config: RunConfig) -> bool:
    return config.grounding.mode != "vlm_only"


def build_grounder(config: RunConfig, out: Path) -> Grounder | None:
    """The grounder itself (None for vlm_only, which asks no one); under Ray the pipeline passes a proxy
    to the run's grounder actor instead."""
    if not uses_grounder(config):
        return None
    return GROUNDERS.create(config.grounding.backend, **grounder_options(config, out))


def build_stage(name: str, config: RunConfig, out: Path, grounder: Grounder | None = None) -> Stage:
    """One stage with its backend constructed (models load later, in setup()). `grounder` is shared by
    the ground and segment stages; without one, each builds its own. Stage workers build their stages
    here, so this is where their file loaders get the run's pixel limit."""
    set_max_image_pixels(config.run.max_image_pixels)
    if name in ("ground", "segment") and grounder is None:
        grounder = build_grounder(config, out)
    if name == "detect":
        detector = DETECTORS.create(config.detector.backend, **config.detector.options)
        return DetectStage(detector, backend_specs(config), config.detector.vocabulary, config.run.max_image_pixels)
    if name == "ground":
        return GroundStage(grounder, config.grounding.mode)
    if name == "segment":
        # A segmenter that finds part boxes with the run's detector (sam) inherits its spec and options.
        options = {
            **config.segmenter.options,
            "run_detector": config.detector.backend,
            "run_detector_options": dict(config.detector.options),
        }
        segmenter = SEGMENTERS.create(config.segmenter.backend, **options)
        return SegmentStage(
            segmenter,
            grounder,
            config.grounding.mode,
            config.grounding.max_reprompts,
        )
    if name == "grasp":
        planner = GRASP_PLANNERS.create(config.grasp.backend, **config.grasp.options)
        return GraspStage(planner, config.grasp.tasks)
    raise SpecError(f"unknown stage {name!r}")


def validate_backends(config: RunConfig, out: Path) -> dict[str, Any]:
    """Construct every stage once in the driver so a bad spec or option fails before Ray starts.

    Returns each stage's declared resources (construction is cheap: no model loads), with the batch size
    of its config section (`batch_size = N` in [detector], [segmenter], [grounding] or [grasp]) if set.
    """
    out_res = {}
    grounder = build_grounder(config, out)
    for name in stage_names(config):
        res = build_stage(name, config, out, grounder).resources
        size = section_of(config, name).options.get("batch_size")
        if size is not None:
            if not isinstance(size, int) or isinstance(size, bool) or size < 1:
                raise SpecError(f"[{_SECTION_OF[name]}] batch_size: expected a positive integer, got {size!r}")
            res = replace(res, batch_size=size)
        out_res[name] = res
    close = getattr(grounder, "close", None)
    if callable(close):
        close()
    return out_res
