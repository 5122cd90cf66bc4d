"""Stages of a long run with one wall-time budget: each runs once, a resumed run skips the done.

``skd_train adapt`` runs its stages (data, baseline, training, report) through a
:class:`StageRunner`; the training stages share what the budget leaves after the others.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Stage:
    """One stage of a run: ``run(deadline)`` does its work, by ``deadline`` (monotonic s)."""

    name: str
    run: Callable[[float], None]
    share: float = 0.0  # of the training minutes; 0: not a training stage (no deadline)
    estimate: Callable[[], float] | None = None  # its minutes, reserved until it has run
    every_run: bool = False  # run on resume too: what it makes is needed in memory


class StageRunner:
    """Run stages in order, each once, within ``max_minutes``; keep the books in ``state``.

    ``state['done']`` names the finished stages (a resumed run skips them, ``every_run`` ones
    excepted); ``state['minutes']`` holds each stage's minutes, added even when it is
    interrupted (Ctrl-C), so that a resumed run gets what is left; ``save()`` writes the state.
    The training minutes are what ``max_minutes`` leaves after the other stages' minutes and
    the ``estimate`` of those still to run; a training stage may run until its ``share``, and
    those of the training stages before it, of them are spent: what a stage runs over comes
    out of the next one, and the run ends within ``max_minutes`` where the estimates hold and
    the fixed work of each stage fits.
    """

    def __init__(self, state: dict, save: Callable[[], None], max_minutes: float) -> None:
        self.state = state
        self.save = save
        self.max_minutes = max_minutes
        self.stages: list[Stage] = []
        self._running: tuple[str, float] | None = None

    def run(self, stages: list[Stage]) -> None:
        """Run each of ``stages`` not done yet, printing the minutes it took (and was allowed)."""
        self.stages = stages
        minutes, done = self.state['minutes'], self.state['done']
        for stage in stages:
            if stage.name in done and not stage.every_run:
                continue
            start = time.monotonic()
            deadline = self._deadline(stage, start)
            self._running = (stage.name, start)
            try:
                stage.run(deadline)
            finally:
                self._running = None
                took = (time.monotonic() - start) / 60
                minutes[stage.name] = minutes.get(stage.name, 0.0) + took
                self.save()
            if stage.name not in done:
                done.append(stage.name)
                self.save()
            allowed = '' if deadline == math.inf else f' of {(deadline - start) / 60:.2f} allowed'
            print(f'skd_train adapt: {stage.name} took {took:.2f} min{allowed}')

    def minutes(self) -> dict[str, float]:
        """Return each stage's minutes so far, in stage order, the running one's included."""
        minutes = dict(self.state['minutes'])
        if self._running is not None:
            name, start = self._running
            minutes[name] = minutes.get(name, 0.0) + (time.monotonic() - start) / 60
        return {stage.name: minutes[stage.name] for stage in self.stages if stage.name in minutes}

    def _deadline(self, stage: Stage, now: float) -> float:
        """Return when a training stage must end (monotonic s; math.inf for the others)."""
        if not stage.share:
            return math.inf
        minutes = self.state['minutes']
        training = [s for s in self.stages if s.share]
        others = [s for s in self.stages if not s.share]
        spent = sum(minutes.get(s.name, 0.0) for s in others)
        reserved = sum(s.estimate() for s in others
                       if s.estimate is not None and s.name not in self.state['done'])  # fmt: skip
        pool = self.max_minutes - spent - reserved
        share = sum(s.share for s in training[: training.index(stage) + 1])
        trained = sum(minutes.get(s.name, 0.0) for s in training)
        return now + 60 * max(share * pool - trained, 0.01)
