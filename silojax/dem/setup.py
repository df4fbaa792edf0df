"""What a scene file or a preset builds for a run: one record, ``Setup``.

``scenefile.load_scene`` and every preset return a ``Setup`` (a discharge:
``presets.DischargeSetup``, which adds its settled bed and its stop rule), so the command
line, the sweeps and the calibration read the same fields from either: the static
``scene``, the traced ``params``, the initial ``state``, the run's ``t_end`` and output
interval (s), the JSON-able ``config`` a results file carries, the stability guard's
``report``, ``notes`` for the user and the ``runner.run`` ``options`` the scene asks for.
"""
from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class Setup:
    scene: object
    params: object
    state: object
    t_end: float  # s
    sample_every: float  # s, the output interval
    config: dict
    report: dict
    notes: list = field(default_factory=list)
    options: dict = field(default_factory=lambda: {"chunk_steps": 2000})  # runner.run keywords
    bed_path: str | None = None  # a discharge's cached bed
    bed_report: dict | None = None  # how that bed was settled (``make_bed``)

    def make_bed(self, progress: bool = True, log: Callable[[str], object] | None = print) -> object:
        """The state the run starts from (a discharge: its settled bed)."""
        return self.state

    def until(self) -> Callable[[object], str | None] | None:
        """The run's stop rule (state -> reason or None), or None."""
        return None

    def run(self, out: str | Path | None = None, **kw: Any) -> object:
        """``runner.run`` from ``make_bed()`` to ``t_end``; keywords override ``options``."""
        from silojax.dem import runner

        st = self.make_bed(progress=kw.get("progress", True), log=kw.get("log", print))
        for k, v in self.options.items():
            if v is not None:
                kw.setdefault(k, v)
        stop = self.until()
        if stop is not None:
            kw.setdefault("until", stop)
            kw.setdefault("record_start", True)  # the bed at t = 0 is the first sample
        return runner.run(self.scene, self.params, st, self.t_end, sample_every=self.sample_every, out=out,
                          scene_json=json.dumps(self.record()), **kw)

    def record(self) -> dict:
        """The scene record a results file carries (``silojax run``, a sweep's case files)."""
        return self.config
