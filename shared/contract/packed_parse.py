"""Parsing a packed batch of token ids into Programs in vectorised passes.

language.parse walks each program token by token in Python (about 26 us for a 12-command program
on this machine), four times the cost of pricing it. Here every grammar rule of language.parse is
one numpy test over the whole batch; a program that passes them all is built from a table of
Instructions, and one that fails any is handed to language.parse, which names the rule it broke.
So the fast path only ever accepts, and the error messages are the parser's own."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from shared.contract.language import ArgumentRule, Instruction, Language, Program, ProgramError

ABSENT = np.iinfo(np.intp).max  # the first position of a token a program does not hold


class PackedParser:
    """Programs from token ids into language.vocabulary, with language.parse's exact outcome."""

    def __init__(self, language: Language):
        self.language = language
        vocabulary = language.vocabulary
        size = len(vocabulary)
        specs = [language.commands.get(token) for token in vocabulary]
        self.is_command = np.array([spec is not None for spec in specs])
        self.takes_number = np.array([spec is not None and spec.argument is not ArgumentRule.NONE for spec in specs])
        self.needs_number = np.array([spec is not None and spec.argument is ArgumentRule.REQUIRED for spec in specs])
        self.is_number = np.array([token in language.numbers for token in vocabulary])
        self.is_execute = np.array([token == language.execute for token in vocabulary])
        number_value = np.array([language.numbers.get(token, 0) for token in vocabulary], dtype=np.int64)
        default = np.array([-1 if spec is None or spec.default_units is None else spec.default_units for spec in specs], dtype=np.int64)
        index = self.index = {token: i for i, token in enumerate(vocabulary)}
        self.requirements = [(index[spec.token], index[needed]) for spec in specs if spec is not None for needed in spec.requires_earlier]
        # One Instruction per (command, units), units -1 for none: shared by every program that uses it.
        self.unit_columns = int(max(number_value.max(), default.max())) + 2
        self.number_value, self.default = number_value, default
        self.instructions = [self._instruction(vocabulary[i], units - 1) for i in range(size) for units in range(self.unit_columns)]

    def _instruction(self, token: str, units: int) -> Instruction:
        if units < 0:
            return Instruction(token, None, 0.0)
        return Instruction(token, units, units * self.language.seconds_per_unit)

    def parse_tokens(self, programs: Sequence[Sequence[str]]) -> list[Program | ProgramError]:
        """parse() of token programs; one holding a token outside the vocabulary gets language.parse's error."""
        tokens = [tuple(program) for program in programs]
        ids = np.fromiter((self.index.get(token, -1) for program in tokens for token in program), dtype=np.intp)
        offsets = np.zeros(len(tokens) + 1, dtype=np.intp)
        np.cumsum(np.fromiter(map(len, tokens), dtype=np.intp, count=len(tokens)), out=offsets[1:])
        if not (ids < 0).any():
            return self.parse(ids, offsets, tokens)
        foreign = set(np.repeat(np.arange(len(tokens)), np.diff(offsets))[ids < 0].tolist())
        known = [i for i in range(len(tokens)) if i not in foreign]
        results: list[Program | ProgramError] = [self._slow(tokens[i]) if i in foreign else None for i in range(len(tokens))]  # type: ignore[misc]
        for i, parsed in zip(known, self.parse_tokens([tokens[i] for i in known]) if known else []):
            results[i] = parsed
        return results

    def parse(self, ids: np.ndarray, offsets: np.ndarray, tokens: list[tuple[str, ...]]) -> list[Program | ProgramError]:
        """A Program or the ProgramError of language.parse for each program ids[offsets[i]:offsets[i+1]]."""
        ids = ids.astype(np.intp)
        lengths = np.diff(offsets).astype(np.intp)
        n = len(lengths)
        program_of = np.repeat(np.arange(n), lengths)
        position = np.arange(len(ids)) - offsets[:-1].astype(np.intp)[program_of]
        last = position == lengths[program_of] - 1
        first = position == 0
        previous = np.where(first, 0, np.roll(ids, 1))
        following = np.where(last, 0, np.roll(ids, -1))
        number_ok = self.is_number[ids] & ~first & self.takes_number[previous]
        bad_token = ~(self.is_command[ids] | self.is_execute[ids] | number_ok)
        bad_token |= self.is_execute[ids] != last  # EXECUTE exactly at the end
        bad_token |= self.needs_number[ids] & (last | ~self.is_number[following])
        bad = np.bincount(program_of, weights=bad_token, minlength=n) > 0
        bad |= (lengths < 2) | (lengths > self.language.max_program_tokens)
        for command, needed in self.requirements:
            at = self._first(ids, command, program_of, position, n)
            bad |= (at != ABSENT) & (self._first(ids, needed, program_of, position, n) > at)
        return self._build(ids, program_of, following, bad, tokens)

    @staticmethod
    def _first(ids: np.ndarray, token: int, program_of: np.ndarray, position: np.ndarray, n: int) -> np.ndarray:
        """Each program's first position of `token`; ABSENT where it has none."""
        first = np.full(n, ABSENT)
        where = ids == token
        np.minimum.at(first, program_of[where], position[where])
        return first

    def _build(self, ids, program_of, following, bad, tokens) -> list[Program | ProgramError]:
        commands = self.is_command[ids]
        units = np.where(self.is_number[following], self.number_value[following], self.default[ids])
        instruction_index = (ids * self.unit_columns + units + 1)[commands]
        picked = tuple(map(self.instructions.__getitem__, instruction_index.tolist()))
        ends = np.cumsum(np.bincount(program_of[commands], minlength=len(bad))).tolist()
        out: list[Program | ProgramError] = [Program(picked[start:end], row_tokens) for start, end, row_tokens in zip([0, *ends[:-1]], ends, tokens)]
        for row in np.flatnonzero(bad).tolist():
            out[row] = self._slow(tokens[row])
        return out

    def _slow(self, tokens: tuple[str, ...]) -> Program | ProgramError:
        try:
            return self.language.parse(tokens)
        except ProgramError as exc:
            return exc
