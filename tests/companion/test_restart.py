"""Checkpoint files of a restarted companion: what cannot be used is one line."""

import pytest

from dualnav.companion.restart import CHECKPOINT_NAME, CheckpointError, load_checkpoint


def test_a_checkpoint_that_is_a_directory_says_so(tmp_path):
    (tmp_path / CHECKPOINT_NAME).mkdir()
    with pytest.raises(CheckpointError, match=r"checkpoint.npz: is a directory, not a checkpoint file$"):
        load_checkpoint(tmp_path, {})


def test_a_missing_checkpoint_says_so(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path, {})
