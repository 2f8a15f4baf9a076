"""Resolving a config's stored players (``run:REF[@EPISODE]``) from the experiment store.

Training never reads the store (``peecctl.core.learning.stored``): ``peecctl train``, the
sweeps and ``peecctl exploit`` call :func:`resolve_stored_players` first, which loads each
named checkpoint (sha256-verified) and refuses, in one line and before anything is written,
an unknown run, an episode the run has no checkpoint of, or a run that has no policy
checkpoint yet. What a run trained against is kept in its params as
``stored_players.<role>.<name>`` = {role, run, episode, sha256} (:func:`stored_params`).
"""

from __future__ import annotations

from collections.abc import Mapping

from peecctl.core.foundation.config import PEECConfig, from_stored, to_dict
from peecctl.core.foundation.errors import CheckpointError, RunNotFound, UsageError
from peecctl.core.foundation.serialization import unpack
from peecctl.core.learning.stored import StoredPlayer, parse_stored, stored_uses
from peecctl.core.store.checkpoints import RESUME_NAME, find_checkpoint, load_verified

#: The params key prefix of what a run trained against.
PARAMS_PREFIX = "stored_players."


#: What a starting point keeps of a resume state's player: all but its experience.
EXPERIENCE_KEYS = ("replay", "rollout", "buffer")


def learner_state(store, run_id: str, role: str, episode: int) -> tuple[dict | None, str | None]:
    """(``role``'s learner state without experience, the file's sha256) from the run's resume state
    when it was written at ``episode`` (a run trained by ``peecctl train`` keeps its latest; a
    finished sweep job keeps none), else (None, None)."""
    try:
        info = find_checkpoint(store, run_id, name=RESUME_NAME)
    except CheckpointError:
        return None, None
    state = unpack(load_verified(info.file, info.sha256))
    if int(state.get("episodes", -1)) != int(episode):
        return None, None
    player = state["players"][role]
    return ({name: {k: v for k, v in part.items() if k not in EXPERIENCE_KEYS}
             for name, part in player.items() if isinstance(part, dict) and name not in EXPERIENCE_KEYS},
            str(info.sha256))


def load_stored_player(store, name: str, role: str, use: str = "opponent") -> StoredPlayer:
    """The stored player ``name`` (``run:REF[@EPISODE]``) of ``role``, its checkpoint verified; as a
    starting point (``use="init"``) with its learner state where the run kept it (:func:`learner_state`)."""
    ref, episode = parse_stored(name)
    try:
        run_id = store.resolve_run(ref)
    except RunNotFound:
        raise UsageError(f"{name}: no run {ref!r} in this store (see `peecctl runs list`)") from None
    record = store.run(run_id)
    steps = sorted(int(s) for s in store.artifacts(run_id, kind="checkpoint")["step"].dropna())
    if not steps:
        raise UsageError(f"{name}: run {run_id} ({record['name']}) has no policy checkpoint yet; train it first")
    if episode is not None and episode not in steps:
        raise UsageError(f"{name}: run {run_id} ({record['name']}) has no checkpoint at episode {episode}; it has "
                         f"{', '.join(map(str, steps))}")
    step = steps[-1] if episode is None else episode
    info = find_checkpoint(store, run_id, step=step)
    state = unpack(load_verified(info.file, info.sha256))
    config = from_stored(record["config"], record.get("config_schema"))
    learner, learner_sha256 = learner_state(store, run_id, role, step) if use == "init" else (None, None)
    return StoredPlayer(name=name, role=role, run_id=run_id, episode=int(step), sha256=str(info.sha256),
                        config=to_dict(config), policy=state["players"][role], learner=learner,
                        learner_sha256=learner_sha256)


def resolve_stored_players(store, config: PEECConfig) -> dict[tuple[str, str], StoredPlayer]:
    """(role, name) -> :class:`StoredPlayer` of every ``run:...`` ``config`` names (each loaded once)."""
    out: dict[tuple[str, str], StoredPlayer] = {}
    for name, role, use in stored_uses(config):
        if (role, name) not in out:
            out[role, name] = load_stored_player(store, name, role, use)
    return out


def stored_params(stored: Mapping[tuple[str, str], StoredPlayer]) -> dict[str, dict]:
    """The params rows that record whom a run trained against (and started from)."""
    return {f"{PARAMS_PREFIX}{role}.{name}": player.record() for (role, name), player in stored.items()}


def check_recorded(store, run_id: str, stored: Mapping[tuple[str, str], StoredPlayer]) -> None:
    """Refuse to resume a run whose stored players' checkpoints changed since it started."""
    params = store.params(run_id)
    recorded = {row.key: row.value for row in params.itertuples(index=False) if row.key.startswith(PARAMS_PREFIX)}
    for key, record in stored_params(stored).items():
        old = recorded.get(key)
        if old is not None and old.get("sha256") != record["sha256"]:
            raise UsageError(f"run {run_id} trained against {key.removeprefix(PARAMS_PREFIX)} at checkpoint sha256 "
                             f"{old['sha256'][:12]}..., which is now {record['sha256'][:12]}...: it cannot be resumed")
