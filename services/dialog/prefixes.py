"""The utterances in progress as prefix decoders, one per source: each token advances its source's
lattice when it arrives, so that at EXECUTE only the last layer and the k-best search remain.

Pure logic beside the assembler, which stays the authority on what an utterance is: at EXECUTE the
decoder is used only when it holds exactly the observations of the completed utterance (the same
objects, in order) and its modality; otherwise (a source forgotten or restarted, a token the
decoder refused, more sources than MAX_SOURCES) the utterance is decoded whole, as before.

Between tokens (when the service has nothing else to do) the utterance is also decoded as if a
plain EXECUTE came next; when it does, that decoding is the answer, computed before EXECUTE."""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Sequence

from services.dialog.candidates import observations_of
from services.dialog.decoder import Decoding, Observation, PrefixDecoder, decode
from services.dialog.hmm import DialogModel
from shared.contract.messages import TokenObservation

# Sources whose lattices are kept. A decoder's tables hold about 125 kB at 16 tokens (2 layers x 47
# states x 7 float tables a token); this many bounds them at a few MB. A source beyond it is decoded
# whole at EXECUTE: slower, not wrong.
MAX_SOURCES = 32


@dataclass
class _Prefix:
    decoder: PrefixDecoder | None  # None: a token was refused, the utterance is decoded whole
    tokens: list[TokenObservation] = field(default_factory=list)
    lookahead: Decoding | None = None  # the decoding of tokens + a plain EXECUTE, once computed


@dataclass(frozen=True)
class LookedAhead:
    """One look-ahead done: the source's decoding as if EXECUTE followed its token `last_seq`."""

    source: str
    last_seq: int
    decoding: Decoding | None  # None: the prefix could not be decoded (it is decoded whole at EXECUTE)
    more: bool  # other utterances still wait for theirs

    @property
    def programs(self) -> tuple[tuple[str, ...], ...]:
        """The programs EXECUTE would bring, most likely first (none when it could not be decoded)."""
        return tuple(c.tokens for c in self.decoding.candidates) if self.decoding is not None else ()


@dataclass
class PrefixDecoders:
    model: DialogModel
    k: int
    target_mass: float | None
    _prefixes: OrderedDict[str, _Prefix] = field(default_factory=OrderedDict)
    incremental: int = 0  # utterances decoded from their prefix, ahead of EXECUTE, and whole (counts for the log)
    looked_ahead: int = 0
    whole: int = 0

    def started(self, source: str, observation: TokenObservation) -> None:
        """The first token of a new utterance of `source`: a fresh decoder."""
        self.drop(source)
        self._prefixes[source] = _Prefix(PrefixDecoder(self.model, observation.modality, self.k, target_mass=self.target_mass))
        while len(self._prefixes) > MAX_SOURCES:
            self._prefixes.popitem(last=False)
        self.advanced(source, observation)

    def advanced(self, source: str, observation: TokenObservation) -> None:
        """A token accepted into `source`'s utterance: its lattice layers, now."""
        prefix = self._prefixes.get(source)
        if prefix is None:
            return
        self._prefixes.move_to_end(source)
        prefix.tokens.append(observation)
        prefix.lookahead = None
        if prefix.decoder is None:
            return
        if observation.modality != prefix.decoder.modality:
            prefix.decoder = None  # the utterance is decoded in its last token's modality, whole
            return
        try:
            prefix.decoder.push(observations_of([observation])[0])
        except ValueError:
            prefix.decoder = None  # decoding it whole reports the error as before

    def drop(self, source: str) -> None:
        """DELETE, a refused utterance, a source restarted: its speculation goes."""
        self._prefixes.pop(source, None)

    def completed(self, source: str, observations: Sequence[TokenObservation], modality: str) -> Decoding:
        """The decoding of a completed utterance: from its prefix when that is exactly the utterance
        before its EXECUTE, else of the whole."""
        prefix = self._prefixes.pop(source, None)
        usable = (prefix is not None and prefix.decoder is not None and prefix.decoder.modality == modality
                  and len(prefix.tokens) == len(observations) - 1 and all(a is b for a, b in zip(prefix.tokens, observations)))
        if usable:
            last = observations_of(observations[-1:])[0]
            if prefix.lookahead is not None and last == Observation(self.model.language.execute):
                self.looked_ahead += 1  # decoded while the diver was still to show EXECUTE: the same observations
                return prefix.lookahead
            try:
                prefix.decoder.push(last)
                self.incremental += 1
                return prefix.decoder.decoding()
            except ValueError:
                pass
        self.whole += 1
        return decode(self.model, observations_of(observations), modality, self.k, target_mass=self.target_mass)

    def look_ahead(self) -> "LookedAhead | None":
        """Decode one utterance in progress as if a plain EXECUTE came next (the most recently
        advanced first): what EXECUTE will decode to unless another token comes. None when no
        utterance waits for its look-ahead."""
        waiting = [(source, p) for source, p in reversed(self._prefixes.items()) if p.lookahead is None and p.decoder is not None and len(p.decoder)]
        if not waiting:
            return None
        source, prefix = waiting[0]
        try:
            prefix.lookahead = prefix.decoder.decoding_with(Observation(self.model.language.execute))  # type: ignore[union-attr]
        except ValueError:
            prefix.decoder = None
        return LookedAhead(source, prefix.tokens[-1].seq, prefix.lookahead, more=len(waiting) > 1)

    def __len__(self) -> int:
        return len(self._prefixes)
