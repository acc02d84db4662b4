"""Pricing a batch of token programs with the assessors' cost model. Pure logic (no Zenoh): the
simulator worker serves it as a queryable and the in-process chain calls it directly."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from shared.robot.assessors import CostModel
from shared.contract.language import ProgramError, load_language
from shared.contract.packed_parse import PackedParser
from shared.contract.messages import ProgramAssessment


class UnknownAssessorSet(ValueError):
    """An assessor set that no data file describes."""


class BatchPricer:
    """Prices token programs with one CostModel per assessor set, built on first use."""

    def __init__(self, profile_path: Path | str | None = None) -> None:
        """profile_path: a vehicle profile TOML in place of the shipped one (shared/robot/kinematics)."""
        self.language = load_language()
        self.parser = PackedParser(self.language)  # the grammar in numpy passes: ~10x language.parse a program
        self.profile_path = profile_path
        self._models: dict[str, CostModel] = {}

    def model(self, assessor_set: str) -> CostModel:
        if assessor_set not in self._models:
            try:
                self._models[assessor_set] = CostModel.from_config(assessor_set, profile_path=self.profile_path)
            except (KeyError, ValueError) as exc:
                raise UnknownAssessorSet(f"unknown assessor set {assessor_set!r}: {exc}") from None
        return self._models[assessor_set]

    def price(self, assessor_set: str, programs: Sequence[Sequence[str]], trajectory_points: int) -> list[ProgramAssessment]:
        """One assessment per program, in order; an inconsistent program gets an error, not a cost."""
        model = self.model(assessor_set)
        parsed, errors = [], {}
        for index, outcome in enumerate(self.parser.parse_tokens(programs)):
            if isinstance(outcome, ProgramError):
                errors[index] = str(outcome)
            else:
                parsed.append((index, outcome))
        results: list[ProgramAssessment | None] = [None] * len(programs)
        for index, error in errors.items():
            results[index] = ProgramAssessment(cost=None, error=error)
        if not parsed:
            return results  # type: ignore[return-value]
        batch = model.evaluate_batch([program for _, program in parsed], trajectory=trajectory_points > 0, trajectory_points=trajectory_points or None)
        values = batch.assessors.tolist()
        costs = batch.cost.tolist()
        risks = [cvar if samples > 1 else None for cvar, samples in zip(batch.cost_cvar.tolist(), batch.samples.tolist())]
        measure = f"CVaR{model.cvar_level:g}"
        trajectories = batch.trajectories.tolist() if batch.trajectories is not None else None
        # The arrays come from our own model: construct without re-validating each float, unless
        # something is not finite, which the validated path then reports clearly.
        construct = ProgramAssessment.model_construct if np.isfinite(batch.assessors).all() and np.isfinite(batch.cost).all() else ProgramAssessment
        for row, (index, _) in enumerate(parsed):
            results[index] = construct(
                assessors=dict(zip(batch.names, values[row])),
                cost=costs[row],
                trajectory=tuple(map(tuple, trajectories[row])) if trajectories is not None else (),
                error="",
                cost_risk=risks[row],
                risk_measure=measure if risks[row] is not None else "",
            )
        return results  # type: ignore[return-value]
