"""The one file hash: chunked reads give hashlib's digest of the whole bytes."""

import hashlib

import numpy as np
import pytest

from spslam.hashing import sha256_file


@pytest.mark.parametrize("size, chunk", [(0, 7), (1, 7), (7, 7), (1000, 7), (3 << 20, 1 << 20)])
def test_sha256_file_is_the_digest_of_the_bytes(tmp_path, size, chunk):
    data = np.random.default_rng(size).integers(0, 256, size, dtype=np.uint8).tobytes()
    path = tmp_path / "f.bin"
    path.write_bytes(data)
    assert sha256_file(path, chunk=chunk) == hashlib.sha256(data).hexdigest()
    assert sha256_file(str(path)) == hashlib.sha256(data).hexdigest()


def test_a_missing_file_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        sha256_file(tmp_path / "missing")
