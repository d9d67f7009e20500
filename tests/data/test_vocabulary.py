"""Tests for sir_pyg.data.vocabulary.LabelVocabulary."""

from __future__ import annotations

import pytest

from sir_pyg.data.vocabulary import LabelVocabulary

LABELS = ("table", "robot", "gripper", "cube", "bowl", "other")


def test_index_of_label_names_follows_the_given_order():
    vocab = LabelVocabulary(LABELS)
    assert len(vocab) == 6
    assert vocab.labels == LABELS
    assert [vocab.index(name) for name in LABELS] == [0, 1, 2, 3, 4, 5]
    assert vocab.indices(["cube", "table", "cube"]) == [3, 0, 3]
    assert vocab.indices([]) == []


def test_aliases_map_instance_names_to_labels():
    vocab = LabelVocabulary(LABELS, aliases={"cube_red": "cube", "cube_blue": "cube"})
    assert vocab.index("cube_red") == vocab.index("cube_blue") == vocab.index("cube") == 3
    assert vocab.index("robot") == 1  # not aliased: the name is the label


def test_aliases_take_precedence_over_label_names():
    vocab = LabelVocabulary(LABELS, aliases={"bowl": "cube"})
    assert vocab.index("bowl") == 3


def test_aliases_are_copied():
    aliases = {"mug": "bowl"}
    vocab = LabelVocabulary(LABELS, aliases=aliases)
    aliases["mug"] = "cube"
    aliases["plate"] = "table"
    assert vocab.index("mug") == 4
    with pytest.raises(KeyError):
        vocab.index("plate")


def test_other_catches_unknown_names_only():
    vocab = LabelVocabulary(LABELS, aliases={"cube_red": "cube"}, other="other")
    assert vocab.other == "other"
    assert vocab.index("spatula") == vocab.index("teapot_3") == 5
    assert vocab.index("cube_red") == 3
    assert vocab.index("table") == 0
    assert "other='other'" in repr(vocab) and "6 labels" in repr(vocab)


def test_unknown_name_error_names_the_instance():
    vocab = LabelVocabulary(LABELS)
    with pytest.raises(KeyError, match="instance 'mystery_mug' has no label"):
        vocab.index("mystery_mug")
    with pytest.raises(KeyError, match="'ghost'"):
        vocab.indices(["cube", "ghost"])


def test_duplicate_labels_rejected():
    with pytest.raises(ValueError, match=r"duplicates: \['cube', 'table'\]"):
        LabelVocabulary(["table", "cube", "table", "cube", "bowl"])


def test_empty_labels_rejected():
    with pytest.raises(ValueError, match="at least one label"):
        LabelVocabulary([])


def test_alias_to_unknown_label_rejected():
    with pytest.raises(ValueError, match=r"map to labels not in the vocabulary: \['mug'\]"):
        LabelVocabulary(LABELS, aliases={"mug_1": "mug", "cube_1": "cube"})


def test_other_not_in_labels_rejected():
    with pytest.raises(ValueError, match="`other` label 'misc' is not in `labels`"):
        LabelVocabulary(LABELS, other="misc")


def test_labels_accept_any_sequence():
    vocab = LabelVocabulary(iter(["a", "b"]))  # consumed once
    assert vocab.labels == ("a", "b")
    assert vocab.index("b") == 1
