"""The run's context, handed to backend factories beside (never inside) the user's options.

Options are the user's: the keys of a config section. Context is the run's: the detector the run uses,
where its prompt store and run folder are. A factory that wants it declares a `context` parameter
(`make(arg, *, context=None, **options)`); one that does not (an older plugin) is called without it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from storage.errors import SpecError
from storage.run_folder import Location

DetectorFactory = Callable[..., Any]  # (spec, **options) -> a Detector (stages.detect.base.Detector)


@dataclass(frozen=True)
class RunContext:
    detector: str = ""  # the run's [detector] spec
    detector_options: Mapping[str, Any] = field(default_factory=dict)  # the run's [detector] options
    prompt_store: Path | None = None  # the run's own prompt store (OUT/prompt-store): [grounding] store = "out"
    shared_store: Path | None = None  # the store used when [grounding] store is unset (None: prompt_store)
    run_folder: Location | None = None  # OUT: a Path, or an ObjectPath (storage/objects.py) in object storage
    make_detector: DetectorFactory | None = None  # builds a detector from a spec (the pipeline's registry)

    def build_detector(self, spec: str, **options: Any) -> Any:
        """A detector other than the run's own instance (e.g. SAM's part detector), built by the run."""
        if self.make_detector is None:
            raise SpecError(f"cannot build detector {spec!r}: this backend needs a run context that can build "
                            "detectors (the pipeline passes one; outside it, pass "
                            "RunContext(make_detector=DETECTORS.create))")
        return self.make_detector(spec, **options)


NO_CONTEXT = RunContext()
