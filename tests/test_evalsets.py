"""Evaluation-set ids: one format, one parse; long ids keep the kind of every override."""

import pytest

from peecctl.core.experiments.evalsets import MAX_LENGTH, EvalSetId
from peecctl.core.experiments.evaluation import evaluation_set_id
from peecctl.core.foundation.config import PEECConfig, from_dict
from peecctl.core.foundation.errors import UsageError
from peecctl.core.report.selection import is_plain_eval_set

# ids as peecctl has always stored them: each must read back to itself
STORED = [
    "heldout-n500-s20240601",
    "heldout-n500-s20240601+game.shooting_radius=50",
    "heldout-n500-s20240601+evaluation.query=sampled",
    "heldout-n500-s20240601+evaluation.amp=off",
    "heldout-n500-s20240601+checkpoint=1000",
    "heldout-n500-s20240601+evaluation.query=sampled+game.speed_ratio=0.5+checkpoint=250",
    "crossplay-n500-s20240601+evader=0123456789ab",
    "crossplay-n500-s20240601+evader=0123456789ab+checkpoint=750+evader_checkpoint=1000",
    "panel-n500-s20240601+evader=flee",
    "panel-n500-s20240601+evader=random-steering+checkpoint=40",
    "panel-n8-s7+pursuer=scripted-k40",
    "panel-n500-s20240601+game.shooting_radius=25,75+pursuer=oracle",
]


@pytest.mark.parametrize("text", STORED)
def test_a_stored_id_reads_back_to_itself(text):
    assert str(EvalSetId.parse(text)) == text


def test_the_parts_of_an_id():
    ident = EvalSetId.parse("crossplay-n500-s20240601+evaluation.query=sampled+evader=0123456789ab+checkpoint=750"
                            "+evader_checkpoint=1000")
    assert (ident.kind, ident.episodes, ident.eval_seed) == ("crossplay", 500, 20240601)
    assert ident.overrides == ("evaluation.query=sampled",)
    assert (ident.evader, ident.pursuer, ident.checkpoint, ident.evader_checkpoint) == ("0123456789ab", None, 750, 1000)
    assert ident.query == "sampled" and not ident.changes_game and not ident.is_plain


@pytest.mark.parametrize(("text", "plain"), [
    ("heldout-n500-s20240601", True),
    ("heldout-n500-s20240601+evaluation.amp=off", True),         # a precision override only
    ("heldout-n500-s20240601+evaluation.query=sampled", False),
    ("heldout-n500-s20240601+game.shooting_radius=50", False),
    ("heldout-n500-s20240601+rewards.capture=5", False),
    ("heldout-n500-s20240601+checkpoint=250", False),
    ("panel-n500-s20240601+evader=flee", False),
    ("heldout-n500-s20240601+0123456789ab", False),               # an older peecctl's digest: overrides unknown
    ("a-100", False),                                             # not an evaluation set id at all
])
def test_plain_held_out_sets(text, plain):
    assert is_plain_eval_set(text) is plain


def test_a_long_id_keeps_the_kind_of_every_override():
    run = PEECConfig()
    pinned = from_dict({"game": {"shooting_radius": 37.5, "speed_ratio": 1.25, "capture_radius": 22.5,
                                 "horizon": 1234.0},
                        "rewards": {"capture": 123.5, "shot": 77.25, "boundary": 3.5},
                        "evaluation": {"query": "sampled"}}, run)
    full = evaluation_set_id(500, 20240601, run, pinned)
    assert len(full._text(list(full.overrides))) > MAX_LENGTH  # too long for the store verbatim
    text = str(full)
    assert len(text) <= MAX_LENGTH
    assert "+game~" in text and "+rewards~" in text and "+evaluation.query=sampled" in text
    back = EvalSetId.parse(text)
    assert back.changes_game and back.query == "sampled" and not back.is_plain
    assert str(back) == text
    assert {section for section, _ in back.digests} == {"game", "rewards"}
    other = from_dict({"game": {"horizon": 1235.0}}, pinned)  # another value: another digest
    assert str(evaluation_set_id(500, 20240601, run, other)) != text
    assert str(full.with_(checkpoint=20000)).endswith("+rewards~" + dict(back.digests)["rewards"] + "+checkpoint=20000")
    with pytest.raises(UsageError, match="longer than the store's 100 characters even with its overrides digested"):
        str(full.with_(kind="crossplay", evader="0123456789ab", checkpoint=20000, evader_checkpoint=20000))


def test_an_id_that_does_not_parse_names_the_part():
    with pytest.raises(ValueError, match="cannot read 'nonsense'"):
        EvalSetId.parse("heldout-n5-s1+nonsense")
    with pytest.raises(ValueError, match="not an evaluation set id"):
        EvalSetId.parse("validation")
    assert EvalSetId.read("validation") is None
