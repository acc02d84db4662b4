"""Assessors (paper III-B, IV-B) and the program cost C = f(risk assessors) + phi(overhead assessors).

An assessor reads the simulated state after each command.  Its *reading* after command k is a
property of the program so far (distance travelled, farthest range reached, elapsed time, ...); its
*output* for command k is what that command adds to the reading.  As in the paper, the program's
value for the assessor is the sum of its outputs over the program, which by construction equals the
reading after the last command, so the number shown to the operator and the number priced are one.

Assessors are plugins: subclass Assessor, give it a `name`, decorate it with @register, and name it
in data/assessors.toml.  Sets of assessors, their kind (risk or overhead), weights and the
normalisation live in that file.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, ClassVar, Mapping, Sequence

import numpy as np
from pydantic import Field, ValidationInfo, field_validator, model_validator

from shared import DATA_DIR
from shared.robot.kinematics.model import EncodedBatch, Simulator, Trace, random_programs
from shared.robot.kinematics.profile import DEFAULT_PROFILE_FILE, RobotProfile, load_vehicle_profile
from shared.contract.language import Language, Program, ProgramError, load_language
from shared.config import ConfigError, load_config
from shared.config.types import Number, Table, broken

DEFAULT_ASSESSOR_FILE = DATA_DIR / "assessors.toml"
KINDS = ("risk", "overhead")
CHUNK_ROWS = 1024  # simulated rows per vectorised pass: big enough to amortise numpy calls, small enough for cache


AssessorConfigError = ConfigError  # the assessor file is invalid or names an unknown set; kept for callers that name it


# -- the plugin interface ------------------------------------------------------------------------------


class Assessor(ABC):
    """Reads a Trace; `readings` is (rows, K), the value of the assessor after each command."""

    name: ClassVar[str]
    unit: ClassVar[str]
    default_kind: ClassVar[str] = "risk"

    def __init__(self, profile: RobotProfile):
        self.profile = profile

    @abstractmethod
    def readings(self, trace: Trace) -> np.ndarray:
        """(rows, K): the assessor's value for the program up to and including command k."""

    def outputs(self, trace: Trace) -> np.ndarray:
        """(rows, K): what each command adds; their sum over the program is the program's value."""
        return np.diff(self.readings(trace), axis=1, prepend=0.0)

    def total(self, trace: Trace) -> np.ndarray:
        """(rows,): the program's value, the sum of the outputs (plugins may compute it directly)."""
        return self.readings(trace)[:, -1]


ASSESSORS: dict[str, type[Assessor]] = {}


def register(cls: type[Assessor]) -> type[Assessor]:
    """Class decorator: make an assessor available to the configuration under its name."""
    if cls.name in ASSESSORS:
        raise ValueError(f"assessor {cls.name!r} is registered twice")
    ASSESSORS[cls.name] = cls
    return cls


def _running_max(values: np.ndarray) -> np.ndarray:
    return np.maximum.accumulate(values, axis=1)


@register
class TotalDistance(Assessor):
    """Distance travelled, surge and heave counted separately (what the flippers must produce)."""

    name, unit = "total_distance", "m"

    def readings(self, trace: Trace) -> np.ndarray:
        return np.cumsum(trace.horizontal_distance + trace.vertical_distance, axis=1)

    def total(self, trace: Trace) -> np.ndarray:
        return trace.horizontal_distance.sum(axis=1) + trace.vertical_distance.sum(axis=1)


@register
class FarthestDistance(Assessor):
    """Largest 3-D distance from the start (the operator) reached so far, inside commands too."""

    name, unit = "farthest_distance", "m"

    def readings(self, trace: Trace) -> np.ndarray:
        return _running_max(trace.max_range)

    def total(self, trace: Trace) -> np.ndarray:
        return trace.max_range.max(axis=1)


@register
class ExecutionTime(Assessor):
    name, unit = "execution_time", "s"

    def readings(self, trace: Trace) -> np.ndarray:
        return trace.end_time

    def total(self, trace: Trace) -> np.ndarray:
        return trace.end_time[:, -1]


@register
class AverageDistance(Assessor):
    """Time-average distance from the operator so far: where most of the execution time is spent."""

    name, unit = "average_distance", "m"

    def readings(self, trace: Trace) -> np.ndarray:
        integral = np.cumsum(trace.range_time_integral, axis=1)
        return np.divide(integral, trace.end_time, out=np.zeros_like(integral), where=trace.end_time > 0)

    def total(self, trace: Trace) -> np.ndarray:
        integral, time = trace.range_time_integral.sum(axis=1), trace.end_time[:, -1]
        return np.divide(integral, time, out=np.zeros_like(integral), where=time > 0)


@register
class Depth(Assessor):
    """Maximum depth reached so far (absolute, positive down). In no shipped set: over the mission
    corpus most programs never leave the start depth, so it scored the start depth on nearly every
    program and informed nothing; depth_excursion measures what changes."""

    name, unit = "depth", "m"

    def readings(self, trace: Trace) -> np.ndarray:
        return _running_max(trace.max_depth)

    def total(self, trace: Trace) -> np.ndarray:
        return trace.max_depth.max(axis=1)


@register
class DepthExcursion(Assessor):
    """Deepest point so far below the start depth, where the diver is (0 if never deeper).

    The operator stays at the start depth: a robot below them is out of their sight and reach, and
    recovering it means a descent (and a diver's deeper, longer dive)."""

    name, unit = "depth_excursion", "m"

    def readings(self, trace: Trace) -> np.ndarray:
        return _running_max(np.maximum(trace.max_depth - trace.start_depth, 0.0))

    def total(self, trace: Trace) -> np.ndarray:
        return np.maximum(trace.max_depth.max(axis=1) - trace.start_depth, 0.0)


@register
class SurfaceTime(Assessor):
    """Seconds spent at the surface: exposed to boats and current, out of the diver's reach."""

    name, unit = "surface_time", "s"

    def readings(self, trace: Trace) -> np.ndarray:
        return np.cumsum(trace.surface_time, axis=1)

    def total(self, trace: Trace) -> np.ndarray:
        return trace.surface_time.sum(axis=1)


@register
class SurfacingDistance(Assessor):
    """Largest horizontal distance from the operator at which the robot has been at the surface.

    A robot surfacing far from a diver is exposed to boats and current and costs the diver an
    ascent to recover; surfacing overhead is harmless.
    """

    name, unit = "surfacing_distance", "m"

    def readings(self, trace: Trace) -> np.ndarray:
        return _running_max(trace.surfaced_range)

    def total(self, trace: Trace) -> np.ndarray:
        return trace.surfaced_range.max(axis=1)


@register
class Energy(Assessor):
    """Overhead: hotel power over time plus propulsive energy per metre over the distance travelled.

    In no shipped set: it is exactly hotel_power x execution_time + energy_per_metre x
    total_distance, two assessors the sets already hold, so it would count them again. It stays a
    plugin for a profile whose power is measured as something else than these two terms."""

    name, unit, default_kind = "energy", "J", "overhead"

    def readings(self, trace: Trace) -> np.ndarray:
        p = self.profile
        per_command = p.hotel_power * trace.duration + p.energy_per_metre * (trace.horizontal_distance + trace.vertical_distance)
        return np.cumsum(per_command, axis=1)

    def total(self, trace: Trace) -> np.ndarray:
        p = self.profile
        travelled = trace.horizontal_distance.sum(axis=1) + trace.vertical_distance.sum(axis=1)
        return p.hotel_power * trace.end_time[:, -1] + p.energy_per_metre * travelled


# -- configuration -------------------------------------------------------------------------------------


class AssessorEntry(Table):
    """One assessor of a set: {name, kind, weight, group}; kind defaults to the assessor's own.

    Assessors of one group measure one physical quantity: they share their weight (each counts
    weight / the group's size), so that quantity is counted once however many read it."""

    unknown_rule: ClassVar[str] = "each assessor is {{name, kind, weight, group}}; unknown keys {names}"

    name: str
    kind: str
    weight: float = 1.0
    group: str = ""

    @model_validator(mode="before")
    @classmethod
    def _default_kind(cls, data: Any) -> Any:
        if isinstance(data, dict) and "kind" not in data and data.get("name") in ASSESSORS:
            return {**data, "kind": ASSESSORS[data["name"]].default_kind}
        return data

    @field_validator("name")
    @classmethod
    def _registered(cls, name: str) -> str:
        if name not in ASSESSORS:
            raise broken(f"unknown assessor {name!r} (known: {sorted(ASSESSORS)})")
        return name

    @field_validator("kind")
    @classmethod
    def _known_kind(cls, kind: str) -> str:
        if kind not in KINDS:
            raise broken(f"kind must be 'risk' or 'overhead', got {kind!r}")
        return kind

    @field_validator("weight", mode="before")
    @classmethod
    def _positive_weight(cls, weight: Any) -> float:
        return _positive_number("weight", weight)


def _positive_number(what: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 or not math.isfinite(value):
        raise broken(f"{what} must be a positive number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class Normalisation:
    method: str  # "corpus-file" | "corpus-median" | "fixed"
    corpus_file: str = ""  # corpus-file: absolute path of the programs, one a line
    corpus_size: int = 0
    corpus_seed: int = 0
    min_commands: int = 1
    max_commands: int = 12
    fixed_scales: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class AssessorConfig:
    path: Path
    sets: dict[str, tuple[AssessorEntry, ...]]
    descriptions: dict[str, str]
    normalisation: Normalisation
    quantile: float
    cvar_level: float = 0.9


class _NormalisationTable(Table):
    method: str
    corpus_file: Any = None  # read only by "corpus-file": a path relative to the assessor file
    # Read only by "corpus-median"; checked there (a fixed normalisation ignores them).
    corpus_size: Any = None
    corpus_seed: Any = None
    min_commands: Any = None
    max_commands: Any = None

    @field_validator("method")
    @classmethod
    def _known_method(cls, method: str) -> str:
        if method not in ("corpus-file", "corpus-median", "fixed"):
            raise broken(f"normalisation.method must be 'corpus-file', 'corpus-median' or 'fixed', got {method!r}")
        return method

    @model_validator(mode="after")
    def _corpus_is_usable(self) -> "_NormalisationTable":
        if self.method == "corpus-file" and (not isinstance(self.corpus_file, str) or not self.corpus_file.strip()):
            raise broken("normalisation.method = 'corpus-file' needs corpus_file, the path of the programs (relative to this file)")
        if self.method != "corpus-median":
            return self
        for key in ("corpus_size", "corpus_seed", "min_commands", "max_commands"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < (0 if key == "corpus_seed" else 1):
                raise broken(f"normalisation.{key} must be a positive integer, got {value!r}")
        if self.min_commands > self.max_commands:
            raise broken("normalisation.min_commands must be <= max_commands")
        if self.corpus_size < 100:
            raise broken("normalisation.corpus_size must be at least 100 for a stable median")
        return self

    def normalisation(self, scales: Mapping[str, float] | None, directory: Path) -> Normalisation:
        if self.method == "fixed":
            return Normalisation(self.method, fixed_scales=tuple(sorted((scales or {}).items())))
        if self.method == "corpus-file":
            return Normalisation(self.method, corpus_file=str((directory / self.corpus_file).resolve()))
        return Normalisation(self.method, corpus_size=self.corpus_size, corpus_seed=self.corpus_seed, min_commands=self.min_commands,
                             max_commands=self.max_commands)


class _FollowTable(Table):
    quantile: Number = Field(gt=0.0, lt=1.0)
    cvar_level: Number = Field(gt=0.0, lt=1.0)


class _SetTable(Table):
    description: str = ""
    assessors: tuple[AssessorEntry, ...] = Field(min_length=1)

    @field_validator("assessors")
    @classmethod
    def _each_once(cls, entries: tuple[AssessorEntry, ...]) -> tuple[AssessorEntry, ...]:
        if len({e.name for e in entries}) != len(entries):
            raise broken("an assessor is listed twice")
        return entries


class _AssessorFile(Table):
    """data/assessors.toml as written."""

    unknown_rule: ClassVar[str] = "unknown sections {names}"

    normalisation: _NormalisationTable
    follow: _FollowTable
    scales: dict[str, Any] | None = Field(None, validate_default=True)  # read only by a fixed normalisation
    sets: dict[str, _SetTable] = Field(min_length=1)

    @field_validator("scales", mode="before")
    @classmethod
    def _scales_of_a_fixed_normalisation(cls, scales: Any, info: ValidationInfo) -> Any:
        fixed = getattr(info.data.get("normalisation"), "method", None) == "fixed"
        if not fixed:
            return scales
        if not isinstance(scales, dict) or not scales:
            raise broken("normalisation.method = 'fixed' needs a [scales] table")
        return {name: _positive_number(f"scales.{name}", value) for name, value in scales.items()}

    @field_validator("sets")
    @classmethod
    def _every_assessor_has_a_scale(cls, sets: dict[str, _SetTable], info: ValidationInfo) -> dict[str, _SetTable]:
        if getattr(info.data.get("normalisation"), "method", None) == "fixed" and info.data.get("scales"):
            for set_name, body in sets.items():
                missing = [e.name for e in body.assessors if e.name not in info.data["scales"]]
                if missing:
                    raise broken(f"sets.{set_name}: no fixed scale for {missing}")
        return sets


def load_assessor_config(path: Path | str | None = None) -> AssessorConfig:
    """Load and validate data/assessors.toml (or another file); ConfigError on any problem."""
    path = Path(path) if path is not None else DEFAULT_ASSESSOR_FILE
    file = load_config(path, _AssessorFile)
    sets = {name: body.assessors for name, body in file.sets.items()}
    descriptions = {name: body.description for name, body in file.sets.items()}
    normalisation = file.normalisation.normalisation(file.scales, path.parent)
    if normalisation.corpus_file and not Path(normalisation.corpus_file).is_file():
        raise ConfigError(path, "normalisation.corpus_file", f"no such file {normalisation.corpus_file}")
    return AssessorConfig(path, sets, descriptions, normalisation, file.follow.quantile, file.follow.cvar_level)


# -- results -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProgramCost:
    """The priced program.  `assessors` holds physical values (expectations over FOLLOW samples)."""

    assessors: dict[str, float]
    cost: float
    risk: float
    overhead: float
    trajectory: tuple[tuple[float, float, float], ...]
    # Beyond the contract: spread over the FOLLOW target tracks (equal to the values without FOLLOW),
    # the number of samples behind the expectation, and each command's share of the cost.
    assessor_quantiles: dict[str, float] = field(default_factory=dict)
    cost_quantile: float = 0.0
    cost_cvar: float = 0.0  # CVaR of the cost at the configured level over the samples (the cost itself without FOLLOW)
    samples: int = 1
    command_costs: tuple[float, ...] = ()


@dataclass(frozen=True)
class BatchCosts:
    """Array form of a batch's costs (the fast path); row i is programs[i]."""

    names: tuple[str, ...]
    assessors: np.ndarray  # (N, A) expectations
    assessor_quantiles: np.ndarray  # (N, A) the configured quantile over FOLLOW samples
    cost: np.ndarray  # (N,)
    risk: np.ndarray
    overhead: np.ndarray
    cost_quantile: np.ndarray
    cost_cvar: np.ndarray  # (N,) CVaR at cvar_level over the FOLLOW samples (the cost without FOLLOW)
    samples: np.ndarray  # (N,) 1 without FOLLOW, M with
    command_costs: np.ndarray  # (N, K) expected contribution of each command to the cost (detail only)
    states: np.ndarray  # (N, K, 6) x, y, z, heading, speed, time after each command, representative sample (detail only)
    lengths: np.ndarray  # (N,) commands per program (columns beyond are padding)
    trajectories: np.ndarray | None  # (N, P, 3) or None


@dataclass(frozen=True)
class TokenResult:
    """One token program's outcome: a cost, or the reason it is not a consistent program."""

    tokens: tuple[str, ...]
    cost: ProgramCost | None
    error: str | None

    @property
    def ok(self) -> bool:
        return self.error is None


# -- the cost model ------------------------------------------------------------------------------------


class CostModel:
    """Prices batches of programs with one assessor set; build it with CostModel.from_config."""

    def __init__(self, simulator: Simulator, set_name: str, entries: Sequence[AssessorEntry], scales: dict[str, float], quantile: float,
                 cvar_level: float = 0.9):
        self.simulator = simulator
        self.profile = simulator.profile
        self.language = simulator.language
        self.set_name = set_name
        self.entries = tuple(entries)
        self.assessor_names = tuple(e.name for e in self.entries)
        self.kinds = {e.name: e.kind for e in self.entries}
        self.scales = {name: float(scales[name]) for name in self.assessor_names}
        self.quantile = quantile
        self.cvar_level = cvar_level
        self._assessors = [ASSESSORS[e.name](self.profile) for e in self.entries]
        weights = shared_weights(self.entries)
        total_weight = sum(weights)
        # Cost per unit of each assessor: weight share over its normalisation scale.
        coefficients = np.array([w / total_weight / self.scales[e.name] for w, e in zip(weights, self.entries)])
        is_risk = np.array([e.kind == "risk" for e in self.entries])
        self._risk_coefficients = np.where(is_risk, coefficients, 0.0)
        self._overhead_coefficients = np.where(is_risk, 0.0, coefficients)

    @classmethod
    def from_config(cls, assessor_set: str = "user-study", profile_path: Path | str | None = None, config_path: Path | str | None = None) -> "CostModel":
        """Load the profile and the assessor configuration, normalise, and return a model for one set."""
        config = load_assessor_config(config_path)
        if assessor_set not in config.sets:
            raise ConfigError(config.path, "sets", f"unknown assessor set {assessor_set!r} (known: {sorted(config.sets)})")
        simulator = _simulator(str(Path(profile_path or DEFAULT_PROFILE_FILE).resolve()))
        entries = config.sets[assessor_set]
        names = tuple(e.name for e in entries)
        if config.normalisation.method == "fixed":
            scales = dict(config.normalisation.fixed_scales)
        else:
            scales = _corpus_median_scales(simulator, names, config.normalisation, config.path)
        return cls(simulator, assessor_set, entries, scales, config.quantile, config.cvar_level)

    # -- evaluation -----------------------------------------------------------------------------------
    def evaluate_batch(self, programs: Sequence[Program], trajectory: bool = False, trajectory_points: int | None = None,
                       detail: bool = False) -> BatchCosts:
        """Price parsed programs in vectorised passes; arrays out. evaluate_encoded of Simulator.encode."""
        return self.evaluate_encoded(self.simulator.encode(programs), trajectory, trajectory_points, detail)

    def evaluate_encoded(self, batch: EncodedBatch, trajectory: bool = False, trajectory_points: int | None = None,
                         detail: bool = False) -> BatchCosts:
        """Price encoded programs (the fast path for workers: no Program objects needed).

        detail adds each command's share of the cost and the state after each command.

        The batch is cut into chunks of about CHUNK_ROWS simulated rows (a FOLLOW program counts one
        row per target track) so that the working arrays stay in cache.
        """
        if not batch.size:
            empty = np.zeros((0, len(self.assessor_names)))
            return BatchCosts(self.assessor_names, empty, empty, np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0),
                              np.zeros(0, dtype=np.intp), np.zeros((0, 0)), np.zeros((0, 0, 6)), np.zeros(0, dtype=np.intp), None)
        weight = np.where(self.simulator.follow_mask(batch.ids).any(axis=1), self.profile.follow_samples, 1)
        chunk_of = (np.cumsum(weight) - 1) // CHUNK_ROWS
        bounds = np.flatnonzero(np.diff(chunk_of)) + 1
        parts = []
        for start, stop in zip(np.concatenate([[0], bounds]), np.concatenate([bounds, [batch.size]])):
            chunk = batch.slice(int(start), int(stop))
            parts.append(self._price(chunk, self.simulator.simulate(chunk, keep_nodes=trajectory), trajectory, trajectory_points, detail))
        return parts[0] if len(parts) == 1 else _concatenate(parts)

    def evaluate(self, programs: Sequence[Program], trajectory: bool = True, trajectory_points: int | None = None) -> list[ProgramCost]:
        """Price parsed programs; one ProgramCost per program, in order (with per-command costs)."""
        result = self.evaluate_batch(programs, trajectory, trajectory_points, detail=True)
        names = self.assessor_names
        values = result.assessors.tolist()
        quantiles = result.assessor_quantiles.tolist()
        command_costs = result.command_costs.tolist()
        costs, risks, overheads = result.cost.tolist(), result.risk.tolist(), result.overhead.tolist()
        cost_q, samples, lengths = result.cost_quantile.tolist(), result.samples.tolist(), result.lengths.tolist()
        cost_cvar = result.cost_cvar.tolist()
        paths = point_tuples(result.trajectories) if result.trajectories is not None else None
        return [
            ProgramCost(
                assessors=dict(zip(names, values[i])),
                cost=costs[i],
                risk=risks[i],
                overhead=overheads[i],
                trajectory=paths[i] if paths is not None else (),
                assessor_quantiles=dict(zip(names, quantiles[i])),
                cost_quantile=cost_q[i],
                cost_cvar=cost_cvar[i],
                samples=samples[i],
                command_costs=tuple(command_costs[i][: lengths[i]]),
            )
            for i in range(len(values))
        ]

    def evaluate_tokens(self, programs: Sequence[Sequence[str]], trajectory: bool = True) -> list[TokenResult]:
        """Parse and price token programs; an inconsistent program gets its error, the others their cost."""
        parsed: list[Program] = []
        slots: list[int] = []
        results: list[TokenResult | None] = []
        for tokens in programs:
            tokens = tuple(tokens)
            try:
                parsed.append(self.language.parse(tokens))
                slots.append(len(results))
                results.append(None)
            except ProgramError as exc:
                results.append(TokenResult(tokens, None, str(exc)))
        for slot, program, cost in zip(slots, parsed, self.evaluate(parsed, trajectory)):
            results[slot] = TokenResult(program.tokens, cost, None)
        return results  # type: ignore[return-value]

    # -- internals ------------------------------------------------------------------------------------
    def _price(self, batch: EncodedBatch, trace: Trace, trajectory: bool, trajectory_points: int | None, detail: bool) -> BatchCosts:
        n = batch.size
        row_values = np.stack([assessor.total(trace) for assessor in self._assessors], axis=1)
        row_risk = row_values @ self._risk_coefficients
        row_overhead = row_values @ self._overhead_coefficients
        row_cost = row_risk + row_overhead
        if detail:
            coefficients = self._risk_coefficients + self._overhead_coefficients
            row_command_costs = sum(c * a.outputs(trace) for c, a in zip(coefficients, self._assessors))
        else:
            row_command_costs = np.zeros((trace.rows, 0))

        plain, followed, m = trace.plain_programs, trace.followed_programs, trace.samples
        n_plain = len(plain)
        values = np.empty((n, row_values.shape[1]))
        values[plain] = row_values[:n_plain]
        quantiles = values.copy()
        cost = np.empty(n)
        risk = np.empty(n)
        overhead = np.empty(n)
        cost[plain], risk[plain], overhead[plain] = row_cost[:n_plain], row_risk[:n_plain], row_overhead[:n_plain]
        cost_quantile = cost.copy()
        cost_cvar = cost.copy()
        command_costs = np.empty((n, row_command_costs.shape[1]))
        command_costs[plain] = row_command_costs[:n_plain]
        samples = np.ones(n, dtype=np.intp)
        representative = np.empty(n, dtype=np.intp)
        representative[plain] = np.arange(n_plain)
        if len(followed):
            grouped = row_values[n_plain:].reshape(len(followed), m, -1)
            values[followed] = grouped.mean(axis=1)
            quantiles[followed] = np.quantile(grouped, self.quantile, axis=1)
            grouped_cost = row_cost[n_plain:].reshape(len(followed), m)
            cost[followed] = grouped_cost.mean(axis=1)
            risk[followed] = row_risk[n_plain:].reshape(len(followed), m).mean(axis=1)
            overhead[followed] = row_overhead[n_plain:].reshape(len(followed), m).mean(axis=1)
            cost_quantile[followed] = np.quantile(grouped_cost, self.quantile, axis=1)
            cost_cvar[followed] = conditional_value_at_risk(grouped_cost, self.cvar_level)
            command_costs[followed] = row_command_costs[n_plain:].reshape(len(followed), m, -1).mean(axis=1)
            samples[followed] = m
            # The plotted path and the states are the lower-median sample by cost (a rank, not the
            # nearest to the median value: with M even two samples tie for that).
            lower_median = np.argsort(grouped_cost, axis=1, kind="stable")[:, (m - 1) // 2]
            representative[followed] = n_plain + np.arange(len(followed)) * m + lower_median
        trajectories = self.simulator.trajectories(trace, representative, trajectory_points) if trajectory else None
        return BatchCosts(
            names=self.assessor_names,
            assessors=values,
            assessor_quantiles=quantiles,
            cost=cost,
            risk=risk,
            overhead=overhead,
            cost_quantile=cost_quantile,
            cost_cvar=cost_cvar,
            samples=samples,
            command_costs=command_costs,
            states=trace.states()[representative] if detail else np.zeros((n, 0, 6)),
            lengths=batch.lengths,
            trajectories=trajectories,
        )

    def describe(self) -> dict[str, object]:
        """The set, its assessors (kind, weight, scale and unit) and the quantile, for reports."""
        return {
            "set": self.set_name,
            "quantile": self.quantile,
            "cvar_level": self.cvar_level,
            "assessors": [
                {"name": e.name, "kind": e.kind, "weight": e.weight, "group": e.group, "share": w / sum(shared_weights(self.entries)),
                 "scale": self.scales[e.name], "unit": ASSESSORS[e.name].unit}
                for e, w in zip(self.entries, shared_weights(self.entries))
            ],
        }


def point_tuples(trajectories: np.ndarray) -> list[tuple[tuple[float, float, float], ...]]:
    """(N, P, 3) trajectories as N tuples of (x, y, z) points."""
    # zip builds the point tuples in C: about 1.4x faster than tuple(map(tuple, row)) over trajectories.tolist()
    # (measured: 64 programs of 32 points 0.16 against 0.22 ms, 1,000 of 32: 3.1 against 4.7 ms).
    xs, ys, zs = (trajectories[..., axis].tolist() for axis in range(3))
    return [tuple(zip(x, y, z)) for x, y, z in zip(xs, ys, zs)]


def _pad_columns(array: np.ndarray, width: int) -> np.ndarray:
    if array.shape[1] == width:
        return array
    padding = [(0, 0), (0, width - array.shape[1])] + [(0, 0)] * (array.ndim - 2)
    return np.pad(array, padding)


def _concatenate(parts: list[BatchCosts]) -> BatchCosts:
    width = max(part.command_costs.shape[1] for part in parts)
    trajectories = None if parts[0].trajectories is None else np.concatenate([part.trajectories for part in parts])
    return BatchCosts(
        names=parts[0].names,
        assessors=np.concatenate([part.assessors for part in parts]),
        assessor_quantiles=np.concatenate([part.assessor_quantiles for part in parts]),
        cost=np.concatenate([part.cost for part in parts]),
        risk=np.concatenate([part.risk for part in parts]),
        overhead=np.concatenate([part.overhead for part in parts]),
        cost_quantile=np.concatenate([part.cost_quantile for part in parts]),
        cost_cvar=np.concatenate([part.cost_cvar for part in parts]),
        samples=np.concatenate([part.samples for part in parts]),
        command_costs=np.concatenate([_pad_columns(part.command_costs, width) for part in parts]),
        states=np.concatenate([_pad_columns(part.states, width) for part in parts]),
        lengths=np.concatenate([part.lengths for part in parts]),
        trajectories=trajectories,
    )


@lru_cache(maxsize=8)
def _simulator(profile_path: str) -> Simulator:
    return Simulator(load_vehicle_profile(profile_path), load_language())


def conditional_value_at_risk(samples: np.ndarray, level: float) -> np.ndarray:
    """CVaR at `level` of each row's equally likely samples: the mean of the worst (1 - level) share.

    Rockafellar and Uryasev's form, VaR + E[(X - VaR)+] / (1 - level) with VaR the level-quantile
    (the ceil(level M)-th smallest of M), which weighs the sample straddling the cut by the part of
    it inside the tail; it lies between the VaR and the worst sample."""
    ordered = np.sort(samples, axis=1)
    m = ordered.shape[1]
    value_at_risk = ordered[:, min(m - 1, max(0, math.ceil(level * m) - 1))]
    excess = np.maximum(ordered - value_at_risk[:, None], 0.0).mean(axis=1)
    return value_at_risk + excess / (1.0 - level)


def shared_weights(entries: Sequence[AssessorEntry]) -> list[float]:
    """Each entry's weight, divided among the members of its group (an entry without one is alone)."""
    sizes = {e.group: sum(other.group == e.group for other in entries) for e in entries if e.group}
    return [e.weight / sizes[e.group] if e.group else e.weight for e in entries]


def reference_corpus(language: Language, normalisation: Normalisation) -> list[Program]:
    """The programs whose medians set the normalisation scales: the corpus file's, or a seeded random corpus."""
    if normalisation.corpus_file:
        lines = Path(normalisation.corpus_file).read_text().splitlines()
        return [language.parse(line.split()) for line in lines if line.strip() and not line.lstrip().startswith("#")]
    rng = np.random.default_rng(normalisation.corpus_seed)
    return random_programs(language, normalisation.corpus_size, rng, normalisation.min_commands, normalisation.max_commands)


@lru_cache(maxsize=32)
def _corpus_median_scales(simulator: Simulator, names: tuple[str, ...], normalisation: Normalisation, path: Path) -> dict[str, float]:
    """Each assessor's median over the reference corpus, among the programs where it is not zero."""
    corpus = reference_corpus(simulator.language, normalisation)
    unit = {name: 1.0 for name in names}
    raw = CostModel(simulator, "corpus", [AssessorEntry(name=n) for n in names], unit, 0.5)
    values = raw.evaluate_batch(corpus).assessors
    scales = {}
    for column, name in enumerate(names):
        active = values[:, column][values[:, column] > 0]
        if len(active) == 0:
            raise ConfigError(path, "normalisation.method", f"assessor {name!r} is zero on every corpus program; give it a fixed scale")
        scales[name] = float(np.median(active))
    return scales


__all__ = [
    "ASSESSORS",
    "Assessor",
    "AssessorConfigError",
    "BatchCosts",
    "CostModel",
    "ProgramCost",
    "TokenResult",
    "conditional_value_at_risk",
    "load_assessor_config",
    "reference_corpus",
    "register",
]
