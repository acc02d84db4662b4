"""Pricing a batch of token programs with the assessors' cost model. Pure logic (no Zenoh): the
simulator worker serves it as a queryable and the in-process chain calls it directly."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from shared.robot.assessors import BatchCosts, CostModel, point_tuples
from shared.robot.kinematics.model import InstructionTable
from shared.contract.language import Program, ProgramError, load_language
from shared.contract.packed_parse import PackedParser, PackedPrograms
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
        self._tables: dict[str, InstructionTable] = {}

    def model(self, assessor_set: str) -> CostModel:
        if assessor_set not in self._models:
            try:
                self._models[assessor_set] = CostModel.from_config(assessor_set, profile_path=self.profile_path)
            except (KeyError, ValueError) as exc:
                raise UnknownAssessorSet(f"unknown assessor set {assessor_set!r}: {exc}") from None
        return self._models[assessor_set]

    def instruction_table(self, assessor_set: str) -> InstructionTable:
        """The parser's instruction table in the set's simulator ids, mapped once."""
        if assessor_set not in self._tables:
            self._tables[assessor_set] = self.model(assessor_set).simulator.instruction_table(self.parser.instructions)
        return self._tables[assessor_set]

    def evaluate_packed(self, assessor_set: str, packed: PackedPrograms, trajectory_points: int) -> tuple[list[int], BatchCosts]:
        """The rows of a batch parsed by self.parser that are programs, in order, and their costs.

        The fast path's rows go from the parser's instruction indices straight to simulator ids. Should
        language.parse have accepted a row the fast path rejected, the whole batch goes through Program
        objects and Simulator.encode instead, so that the model still sees one batch in row order."""
        model = self.model(assessor_set)
        options = dict(trajectory=trajectory_points > 0, trajectory_points=trajectory_points or None)
        if any(isinstance(outcome, Program) for outcome in packed.slow.values()):
            outcomes = self.parser.programs(packed)
            rows = [index for index, outcome in enumerate(outcomes) if isinstance(outcome, Program)]
            return rows, model.evaluate_batch([outcomes[index] for index in rows], **options)
        batch = self.instruction_table(assessor_set).encode(packed.instruction_index, packed.command_counts)
        return np.flatnonzero(packed.accepted).tolist(), model.evaluate_encoded(batch, **options)

    def price(self, assessor_set: str, programs: Sequence[Sequence[str]], trajectory_points: int) -> list[ProgramAssessment]:
        """One assessment per program, in order; an inconsistent program gets an error, not a cost."""
        model = self.model(assessor_set)
        packed = self.parser.pack_tokens(programs)
        results: list[ProgramAssessment | None] = [None] * len(programs)
        for index, outcome in packed.slow.items():
            if isinstance(outcome, ProgramError):
                results[index] = ProgramAssessment(cost=None, error=str(outcome))
        rows, batch = self.evaluate_packed(assessor_set, packed, trajectory_points)
        if not rows:
            return results  # type: ignore[return-value]
        values = batch.assessors.tolist()
        costs = batch.cost.tolist()
        risks = [cvar if samples > 1 else None for cvar, samples in zip(batch.cost_cvar.tolist(), batch.samples.tolist())]
        measure = f"CVaR{model.cvar_level:g}"
        paths = point_tuples(batch.trajectories) if batch.trajectories is not None else [()] * len(rows)
        # The arrays come from our own model: construct without re-validating each float, unless
        # something is not finite, which the validated path then reports clearly.
        construct = ProgramAssessment.model_construct if np.isfinite(batch.assessors).all() and np.isfinite(batch.cost).all() else ProgramAssessment
        for row, index in enumerate(rows):
            results[index] = construct(
                assessors=dict(zip(batch.names, values[row])),
                cost=costs[row],
                trajectory=paths[row],
                error="",
                cost_risk=risks[row],
                risk_measure=measure if risks[row] is not None else "",
            )
        return results  # type: ignore[return-value]

