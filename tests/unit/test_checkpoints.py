import numpy as np
import pytest
import torch

from pipeline.errors import InputError
from pipeline.io.checkpoints import list_checkpoints, load_latest, save_checkpoint
from pipeline.io.trajectory import read_tum, write_tum


def _state(i):
    g = torch.Generator().manual_seed(i)
    return {"frame": i, "x": torch.randn(5, generator=g), "rng": g.get_state(), "names": ["a"]}


def test_round_trip_and_pruning(tmp_path):
    for i in (10, 20, 30):
        save_checkpoint(tmp_path, i, _state(i), keep=2)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["ckpt-00000020.pt", "ckpt-00000030.pt"]
    step, state = load_latest(tmp_path)
    assert step == 30 and state["frame"] == 30
    assert torch.equal(state["x"], _state(30)["x"])
    assert torch.equal(state["rng"], _state(30)["rng"])


@pytest.mark.parametrize("damage", ["truncate", "flip", "no-hash"])
def test_damaged_newest_falls_back_to_previous(tmp_path, damage):
    save_checkpoint(tmp_path, 1, _state(1))
    newest = save_checkpoint(tmp_path, 2, _state(2))
    data = bytearray(newest.read_bytes())
    if damage == "truncate":
        newest.write_bytes(bytes(data[: len(data) // 2]))
    elif damage == "flip":
        data[len(data) // 2] ^= 0xFF
        newest.write_bytes(bytes(data))
    else:
        newest.with_name(newest.name + ".sha256").unlink()
    warnings = []
    step, state = load_latest(tmp_path, warn=warnings.append)
    assert step == 1 and state["frame"] == 1
    assert len(warnings) == 1 and "ckpt-00000002.pt" in warnings[0]


def test_no_checkpoint(tmp_path):
    assert load_latest(tmp_path / "none") is None


def test_checkpoint_with_code_is_refused(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    p = save_checkpoint(tmp_path, 1, {"x": Evil()})
    warnings = []
    assert load_latest(tmp_path, warn=warnings.append) is None
    assert "cannot be loaded" in warnings[0] and p.name in warnings[0]


def test_tum_round_trip(tmp_path):
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, :3, :3] = Rotation.random(5, random_state=1).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(5, 3))
    ts = 1000 + np.arange(5) / 30
    write_tum(tmp_path / "t.txt", ts, poses)
    t2, p2 = read_tum(tmp_path / "t.txt")
    np.testing.assert_allclose(t2, ts, atol=1e-6)
    np.testing.assert_allclose(p2, poses, atol=1e-8)
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(InputError, match="line 1"):
        read_tum(tmp_path / "bad.txt")
