"""Reading checkpoints: the file format and its error messages (tests/verification/
test_resume.py shows that a resumed run repeats the uninterrupted one)."""

import json

import numpy as np
import pytest

from ngorgano.errors import CaseError
from ngorgano.runs import checkpoint


def write_state(directory, arrays=checkpoint.REQUIRED_ARRAYS, **meta):
    """A state file with ``meta`` and, for the rest of what a checkpoint holds, placeholders."""
    directory.mkdir(parents=True, exist_ok=True)
    meta = {k: None for k in checkpoint.REQUIRED_META} | meta
    with (directory / checkpoint.STATE).open("wb") as f:
        np.savez(f, meta=np.array(json.dumps(meta)), **{k: np.zeros((2, 3)) for k in arrays})


def test_load_reads_meta_and_arrays(tmp_path):
    write_state(tmp_path, format=checkpoint.FORMAT, t=0.5, run={"entries": []})
    ck = checkpoint.load(tmp_path)
    assert ck.t == 0.5
    assert ck.run == {"entries": []}
    assert ck.arrays["u"].shape == (2, 3)
    assert "meta" not in ck.arrays


def test_load_names_what_an_incomplete_checkpoint_lacks(tmp_path):
    write_state(tmp_path, arrays=("points", "reference", "material", "velocity"), format=checkpoint.FORMAT)
    with pytest.raises(CaseError) as err:
        checkpoint.load(tmp_path)
    assert str(err.value) == (
        f"{tmp_path / 'state.npz'}: --resume: the checkpoint is incomplete: missing 'u'; "
        "start a new run (--overwrite) instead"
    )


def test_load_without_a_checkpoint(tmp_path):
    with pytest.raises(CaseError) as err:
        checkpoint.load(tmp_path / "run" / "checkpoint")
    assert str(err.value) == (
        f"{tmp_path / 'run' / 'checkpoint'}: no checkpoint to resume from (expected state.npz); "
        "run without --resume"
    )


def test_load_rejects_a_broken_file(tmp_path):
    (tmp_path / checkpoint.STATE).write_bytes(b"not a numpy archive")
    with pytest.raises(CaseError, match=r"state\.npz: expected a checkpoint, found an unreadable file"):
        checkpoint.load(tmp_path)


def test_load_rejects_another_format(tmp_path):
    write_state(tmp_path, format=checkpoint.FORMAT + 1, t=0.0)
    with pytest.raises(CaseError) as err:
        checkpoint.load(tmp_path)
    assert str(err.value) == (
        f"{tmp_path / 'state.npz'}: expected checkpoint format {checkpoint.FORMAT}, found {checkpoint.FORMAT + 1}"
    )


def test_clear_removes_state_and_meshes_only(tmp_path):
    write_state(tmp_path, format=checkpoint.FORMAT)
    for name in ("mesh_0000.vol", "mesh_0003.vol", "notes.txt"):
        (tmp_path / name).write_text("x")
    checkpoint.clear(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
