"""Reading and comparing the output folders of studies (shared by the study tests)."""

import json
import os

import numpy as np

from sweeps import execution


def read(path):
    with open(path, "rb") as f:
        return f.read()


def summary(d):
    with open(os.path.join(d, "summary.json")) as f:
        return json.load(f)


def same_tables(a, b, names):
    """The named files of two study folders are byte for byte the same."""
    for name in names:
        assert read(os.path.join(a, name)) == read(os.path.join(b, name)), name


def same_chunks(a, b):
    """Both folders hold the same chunk files, array for array (at least one)."""

    def chunks(d):  # a kill can leave a .tmp-* file behind; it is never read
        return sorted(
            f
            for f in os.listdir(os.path.join(d, "chunks"))
            if f.startswith("chunk_") and f.endswith(".npz")
        )

    ca, cb = chunks(a), chunks(b)
    assert ca == cb and ca
    for f in ca:
        za = execution.load_npz(os.path.join(a, "chunks", f))
        zb = execution.load_npz(os.path.join(b, "chunks", f))
        assert za.keys() == zb.keys()
        for k in za:
            np.testing.assert_array_equal(za[k], zb[k], err_msg=f"{f}:{k}")
