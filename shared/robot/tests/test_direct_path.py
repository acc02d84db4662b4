"""The direct path (packed parser arrays -> InstructionTable -> CostModel.evaluate_encoded) gives,
bit for bit, what parsing into Program objects and Simulator.encode + evaluate give."""

import dataclasses
import re

import numpy as np
import pytest

from shared.contract.language import Instruction, Program, ProgramError
from shared.contract.messages import SimulationRequest
from shared.contract.tests.test_packed_parse import _mutated
from shared.robot.kinematics.model import ModelError, random_programs
from shared.robot.pricing import BatchPricer

PRICER = BatchPricer()
LANGUAGE = PRICER.language


def _batch(seed: int, count: int) -> list[tuple[str, ...]]:
    """Consistent programs (FOLLOW included), mutations of them and random token strings, shuffled."""
    rng = np.random.default_rng(seed)
    consistent = [p.tokens for p in random_programs(LANGUAGE, count, rng, min_commands=1, max_commands=14, allow_follow=True)]
    vocabulary = LANGUAGE.vocabulary
    noise = [tuple(vocabulary[int(i)] for i in rng.integers(0, len(vocabulary), int(rng.integers(1, 10)))) for _ in range(count // 2)]
    batch = consistent + _mutated(consistent, rng) + noise
    return [batch[i] for i in rng.permutation(len(batch))]


def _packed(tokens):
    """Parsed as a worker parses a request (at most MAX_CANDIDATES programs), else as BatchPricer.price does."""
    if len(tokens) > 1000:
        return PRICER.parser.pack_tokens(tokens)
    request = SimulationRequest.pack("r", "field", tokens)
    ids, offsets = request.arrays()
    return PRICER.parser.parse_arrays(ids, offsets, request.programs())


def _parse(tokens):
    try:
        return LANGUAGE.parse(tokens)
    except ProgramError as exc:
        return exc


def _through_programs(assessor_set, tokens, trajectory_points):
    """The path before the direct one: Program objects, then Simulator.encode inside evaluate_batch."""
    outcomes = [_parse(t) for t in tokens]
    rows = [i for i, outcome in enumerate(outcomes) if isinstance(outcome, Program)]
    costs = PRICER.model(assessor_set).evaluate_batch([outcomes[i] for i in rows], trajectory=trajectory_points > 0,
                                                      trajectory_points=trajectory_points or None)
    return rows, costs


def _assert_identical(got, expected):
    for field in dataclasses.fields(expected):
        a, b = getattr(got, field.name), getattr(expected, field.name)
        if isinstance(b, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), field.name
        else:
            assert a == b, field.name


def test_the_table_encodes_exactly_as_simulator_encode():
    tokens = _batch(3, 300)
    packed = _packed(tokens)
    simulator = PRICER.model("field").simulator
    direct = PRICER.instruction_table("field").encode(packed.instruction_index, packed.command_counts)
    programs = [LANGUAGE.parse(tokens[row]) for row in np.flatnonzero(packed.accepted).tolist()]
    encoded = simulator.encode(programs)
    assert direct.ids.dtype == encoded.ids.dtype and np.array_equal(direct.ids, encoded.ids)
    assert np.array_equal(direct.lengths, encoded.lengths)
    assert simulator.follow_mask(direct.ids).any(), "FOLLOW is in the batch"


@pytest.mark.parametrize("assessor_set", ["field", "user-study"])
@pytest.mark.parametrize("trajectory_points", [0, 9])
def test_costs_are_bit_identical_to_the_path_through_programs(assessor_set, trajectory_points):
    tokens = _batch(17, 700)  # with FOLLOW's samples, more than one CHUNK_ROWS chunk
    rows, costs = PRICER.evaluate_packed(assessor_set, _packed(tokens), trajectory_points)
    expected_rows, expected = _through_programs(assessor_set, tokens, trajectory_points)
    assert rows == expected_rows and len(rows) >= 700
    assert (costs.samples > 1).any()
    _assert_identical(costs, expected)


def test_a_row_only_language_parse_accepts_is_priced_with_the_others_in_order():
    tokens = _batch(5, 40)
    packed = _packed(tokens)
    accepted = np.flatnonzero(packed.accepted)
    moved = int(accepted[len(accepted) // 2])  # as if the fast path had rejected it
    before = int(packed.accepted[:moved].sum())
    start = int(packed.command_counts[:before].sum())
    stop = start + int(packed.command_counts[before])
    forced = dataclasses.replace(
        packed,
        accepted=np.where(np.arange(packed.count) == moved, False, packed.accepted),
        instruction_index=np.delete(packed.instruction_index, np.arange(start, stop)),
        command_counts=np.delete(packed.command_counts, before),
        slow={**packed.slow, moved: LANGUAGE.parse(tokens[moved])},
    )
    rows, costs = PRICER.evaluate_packed("field", forced, 5)
    expected_rows, expected = _through_programs("field", tokens, 5)
    assert rows == expected_rows and moved in rows
    _assert_identical(costs, expected)


def test_an_instruction_the_simulator_lacks_raises_encodes_error():
    simulator = PRICER.model("field").simulator
    known = Instruction("FORWARD", 2, 2 * LANGUAGE.seconds_per_unit)
    too_long = Instruction("FORWARD", simulator.max_units + 1, (simulator.max_units + 1) * LANGUAGE.seconds_per_unit)
    for wrong in (Instruction("WARP", None, 0.0), too_long):
        table = simulator.instruction_table([known, wrong])
        with pytest.raises(ModelError) as expected:
            simulator.encode([Program((known,), ()), Program((known, wrong), ())])
        with pytest.raises(ModelError, match=f"^{re.escape(str(expected.value))}$"):
            table.encode(np.array([0, 0, 1]), np.array([1, 2]))
        assert table.encode(np.array([0, 0]), np.array([1, 1])).ids.tolist() == simulator.encode([Program((known,), ())] * 2).ids.tolist()


def test_inconsistent_rows_keep_the_parsers_error():
    tokens = _batch(9, 60)
    packed = _packed(tokens)
    for row, outcome in packed.slow.items():
        assert isinstance(outcome, ProgramError) and str(outcome) == str(_parse(tokens[row]))
    assert packed.slow and not packed.accepted[list(packed.slow)].any()
