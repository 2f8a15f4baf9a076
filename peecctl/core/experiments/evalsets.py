"""Evaluation-set ids: which episodes, players and settings a stored set of episode records holds.

Every stored episode record belongs to a set named by an :class:`EvalSetId`, written and read
only here::

    heldout-n500-s20240601                                  peecctl eval RUN
    heldout-n500-s20240601+game.shooting_radius=50          a pinned parameter (sensitivity)
    heldout-n500-s20240601+evaluation.query=sampled         sampled instead of greedy queries
    heldout-n500-s20240601+checkpoint=1000                  an earlier checkpoint
    crossplay-n500-s20240601+evader=<run id>                another run's evader (cross-play)
    panel-n500-s20240601+evader=flee                        a reference evader (the panel)
    panel-n500-s20240601+pursuer=scripted-k40+checkpoint=N  a reference pursuer vs the run's evader

The parts come in this order: the kind, the number of episodes and the evaluation seed; the
overrides of the run's config (``key=value``, sorted by key); the opponent; the checkpoint of
the run's player, then of the other run's evader. An id longer than the store's 100
characters keeps every part but the values of the ``game.*`` / ``rewards.*`` overrides, which
become one digest per section (``+game~1a2b3c4d``): the kind of each override is never lost.
Ids that older peecctl versions shortened to a bare digest (``...+1a2b3c4d5e6f``) still parse,
as sets with overrides of unknown kind.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass

from peecctl.core.foundation.errors import UsageError

#: The store's limit on an evaluation set id (``episodes.eval_set``).
MAX_LENGTH = 100
#: What the episodes of a set played: the run's own players, a pairing across runs, reference players.
KINDS = ("heldout", "crossplay", "panel")
#: Override sections whose values may be digested in a long id; ``evaluation.*`` stays verbatim.
DIGESTED_SECTIONS = ("game", "rewards")
_DIGEST = 8

_HEAD = re.compile(r"(?P<kind>[a-z]+)-n(?P<episodes>\d+)-s(?P<seed>\d+)")
#: A part after "+" starts with a letter (a key) or is an older id's 12-digit digest; anything else
#: continues the value before it (``1e+16``).
_PART = re.compile(r"[A-Za-z_]|[0-9a-f]{12}$")
_LEGACY_DIGEST = re.compile(r"[0-9a-f]{12}")


@dataclass(frozen=True)
class EvalSetId:
    """One evaluation set's id, as parts.

    Attributes:
        kind: ``heldout`` (the run's own players), ``crossplay`` (its pursuer vs another run's
            evader) or ``panel`` (a player of the run vs a reference player).
        episodes: the number of held-out episodes.
        eval_seed: the evaluation seed the episode seeds are drawn from.
        overrides: ``("game.shooting_radius=50", ...)``, sorted: settings that differ from the run's.
        digests: ``(("game", "1a2b3c4d"), ...)``: overrides of a section known only by digest.
        pursuer: the reference pursuer the run's evader played (panel), e.g. ``scripted-k40``.
        evader: the reference evader (panel, e.g. ``flee``) or the other run's id (cross-play).
        checkpoint: the run's checkpoint step, None for its latest.
        evader_checkpoint: the other run's evader checkpoint step (cross-play), None for latest.
    """

    kind: str
    episodes: int
    eval_seed: int
    overrides: tuple[str, ...] = ()
    digests: tuple[tuple[str, str], ...] = ()
    pursuer: str | None = None
    evader: str | None = None
    checkpoint: int | None = None
    evader_checkpoint: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"evaluation set kind {self.kind!r}: one of {', '.join(KINDS)}")
        object.__setattr__(self, "overrides", tuple(sorted(self.overrides)))

    # -- writing ------------------------------------------------------------------------------

    def _text(self, overrides: list[str]) -> str:
        parts = [f"{self.kind}-n{self.episodes}-s{self.eval_seed}", *overrides]
        parts += [f"{section}~{digest}" for section, digest in self.digests]
        if self.pursuer is not None:
            parts.append(f"pursuer={self.pursuer}")
        if self.evader is not None:
            parts.append(f"evader={self.evader}")
        if self.checkpoint is not None:
            parts.append(f"checkpoint={self.checkpoint}")
        if self.evader_checkpoint is not None:
            parts.append(f"evader_checkpoint={self.evader_checkpoint}")
        return "+".join(parts)

    def __str__(self) -> str:
        text = self._text(list(self.overrides))
        if len(text) <= MAX_LENGTH:
            return text
        kept = [o for o in self.overrides if o.split(".", 1)[0] not in DIGESTED_SECTIONS]
        digests = []
        for section in DIGESTED_SECTIONS:
            group = [o for o in self.overrides if o.split(".", 1)[0] == section]
            if group:
                digests.append((section, hashlib.sha256("+".join(group).encode()).hexdigest()[:_DIGEST]))
        text = EvalSetId(self.kind, self.episodes, self.eval_seed, tuple(kept), (*self.digests, *digests),
                         self.pursuer, self.evader, self.checkpoint, self.evader_checkpoint)._text(kept)
        if len(text) > MAX_LENGTH:
            raise UsageError(f"evaluation set id {text!r} is longer than the store's {MAX_LENGTH} characters "
                             "even with its overrides digested: evaluate with fewer overrides")
        return text

    # -- reading ------------------------------------------------------------------------------

    @classmethod
    def parse(cls, text: str) -> EvalSetId:
        """The parts of a stored id; a ValueError names what does not parse."""
        head, *pieces = str(text).split("+")
        tokens: list[str] = []
        for piece in pieces:
            if tokens and not _PART.match(piece):
                tokens[-1] += "+" + piece
            else:
                tokens.append(piece)
        match = _HEAD.fullmatch(head)
        if match is None or match["kind"] not in KINDS:
            raise ValueError(f"{text!r} is not an evaluation set id (KIND-nEPISODES-sSEED...)")
        fields: dict = {"overrides": [], "digests": []}
        for token in tokens:
            key, sep, value = token.partition("=")
            if key in ("pursuer", "evader") and sep:
                fields[key] = value
            elif key in ("checkpoint", "evader_checkpoint") and value.isdigit():
                fields[key] = int(value)
            elif sep and key.split(".", 1)[0] in (*DIGESTED_SECTIONS, "evaluation") and "." in key:
                fields["overrides"].append(token)
            elif "~" in token:
                fields["digests"].append(tuple(token.split("~", 1)))
            elif _LEGACY_DIGEST.fullmatch(token):
                fields["digests"].append(("overrides", token))
            else:
                raise ValueError(f"{text!r}: cannot read {token!r}")
        return cls(match["kind"], int(match["episodes"]), int(match["seed"]), tuple(fields.pop("overrides")),
                   tuple(fields.pop("digests")), **fields)

    @classmethod
    def read(cls, text: str) -> EvalSetId | None:
        """:meth:`parse`, or None for a set id of another format (e.g. a test's own name)."""
        try:
            return cls.parse(text)
        except ValueError:
            return None

    # -- what a set is ------------------------------------------------------------------------

    def override_value(self, key: str) -> str | None:
        """The value of override ``key`` (``"evaluation.query"`` -> ``"sampled"``), None if not set."""
        for item in self.overrides:
            name, _, value = item.partition("=")
            if name == key:
                return value
        return None

    @property
    def changes_game(self) -> bool:
        """True when the set pins ``game.*`` / ``rewards.*`` values (verbatim or by digest)."""
        return (any(o.split(".", 1)[0] in DIGESTED_SECTIONS for o in self.overrides)
                or any(section != "evaluation" for section, _ in self.digests))

    @property
    def is_plain(self) -> bool:
        """The run's own latest players on the held-out episodes with its own game, as ``peecctl
        eval RUN`` writes it (a precision override, ``evaluation.amp``, may be there)."""
        return (self.kind == "heldout" and not self.changes_game and self.override_value("evaluation.query") is None
                and self.pursuer is None and self.evader is None and self.checkpoint is None)

    def plays_latest_of(self, run_id: str, owner: str) -> bool:
        """True when this set, stored under run ``owner``, played run ``run_id``'s latest checkpoint:
        its own player at the latest (``owner == run_id``, no checkpoint part) or, in cross-play,
        ``run_id``'s latest evader. Such a set goes stale when that run trains on."""
        return ((owner == run_id and self.checkpoint is None)
                or (self.evader == run_id and self.evader_checkpoint is None))

    @property
    def query(self) -> str:
        """How the set's queries were decided: ``greedy`` unless ``evaluation.query`` says otherwise."""
        return self.override_value("evaluation.query") or "greedy"

    def with_(self, **changes) -> EvalSetId:
        """A copy with some parts changed (``kind=``, ``evader=``, ``checkpoint=``, ...)."""
        values = {name: getattr(self, name) for name in self.__dataclass_fields__}
        return EvalSetId(**{**values, **changes})
