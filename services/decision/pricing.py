"""What the decision sends to the simulator for a CandidateSet, and what it says when a cost stays
unknown. Pure logic: the decision service and the in-process chain price the same programs."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from pydantic import Field

from shared.config import DataModel, load_config
from shared.contract.messages import CandidateSet, ProgramAssessment


def programs_to_price(candidate_set: CandidateSet, price_top: int) -> list[tuple[str, ...]]:
    """The tokens of the `price_top` most likely candidates (the rest are too unlikely to matter)."""
    return [candidate.tokens for candidate in candidate_set.candidates[:price_top]]


def unknown_cost_report(assessments: Sequence[ProgramAssessment | None], workers_alive: Sequence[str]) -> str | None:
    """The error to report when some programs came back unpriced; None when every one was priced."""
    unknown = sum(assessment is None for assessment in assessments)
    if not unknown:
        return None
    return f"cost unknown for {unknown} of {len(assessments)} candidates (workers alive: {list(workers_alive) or 'none'})"


def decision_cost(assessment: ProgramAssessment) -> float | None:
    """The C the decision weighs: the risk measure for a stochastic program, else its (exact) cost.

    A FOLLOW's mean cost hides the tracks where the target ran or was lost; the decision is about
    whether to risk the task, so it takes the tail (CVaR) the simulator reports beside the mean."""
    return assessment.cost_risk if assessment.cost_risk is not None and assessment.cost is not None else assessment.cost


def decision_assessments(assessments: Sequence[ProgramAssessment | None]) -> list[ProgramAssessment | None]:
    """The assessments with `cost` set to decision_cost (unchanged for deterministic programs)."""
    return [a if a is None or a.cost_risk is None or a.cost is None else a.model_copy(update={"cost": decision_cost(a)}) for a in assessments]


# The decision weighs costs and assessor values only: it asks for no trajectory (a viewer that draws
# the candidates' paths computes them itself: riskchat/foxglove). The costs are the same either way
# (the paths are sampled after the run), and pricing 64 plain candidates takes 0.98 ms instead of 1.39.
TRAJECTORY_POINTS = 0

# -- where to price: in this process or on the simulator workers ----------------------------------

ROUTE_FILE = Path(__file__).with_name("data") / "pricing_route.toml"
FOLLOW = "FOLLOW"


class PathCost(DataModel):
    """Wall time of pricing a batch one way, fitted to `riskchat bench pricing` (least squares over
    the batch sizes measured): fixed + per plain program + per FOLLOW program, milliseconds."""

    fixed_ms: float = Field(ge=0)
    per_program_ms: float = Field(ge=0)
    per_follow_ms: float = Field(ge=0)

    def predict_ms(self, plain: int, follow: int) -> float:
        return self.fixed_ms + self.per_program_ms * plain + self.per_follow_ms * follow


class PricingRoute(DataModel):
    """The measured cost of both paths; a batch is priced where it is predicted to take less."""

    in_process: PathCost
    workers: PathCost
    measured: str = Field(min_length=1, description="when, with which command, under what load")

    @classmethod
    def load(cls, path: Path | None = None) -> "PricingRoute":
        return load_config(path or ROUTE_FILE, cls, "route")

    def in_process_is_cheaper(self, programs: Sequence[Sequence[str]]) -> bool:
        """True when pricing these programs here is predicted faster than on the workers."""
        follow = sum(FOLLOW in tokens for tokens in programs)
        plain = len(programs) - follow
        return self.in_process.predict_ms(plain, follow) <= self.workers.predict_ms(plain, follow)


def fit_path_cost(samples: Sequence[tuple[int, int, float]]) -> PathCost:
    """(plain, follow, ms) medians -> the least-squares PathCost (coefficients floored at 0)."""
    design = np.array([[1.0, plain, follow] for plain, follow, _ in samples])
    times = np.array([ms for _, _, ms in samples])
    coefficients, *_ = np.linalg.lstsq(design, times, rcond=None)
    fixed, per_program, per_follow = (max(0.0, float(c)) for c in coefficients)
    return PathCost(fixed_ms=round(fixed, 4), per_program_ms=round(per_program, 5), per_follow_ms=round(per_follow, 4))
