"""The diagnosis runs its normal equations on one OpenBLAS thread and gives the count back."""

import numpy as np
import pytest

from magrs.diagnose._blas import blas_threads, one_blas_thread


def test_one_blas_thread_inside_and_the_previous_count_after():
    before = blas_threads()
    if not before:
        pytest.skip("no OpenBLAS loaded in this process")
    with one_blas_thread():
        assert blas_threads() == [1] * len(before)
        j = np.arange(600.0).reshape(200, 3)
        np.testing.assert_allclose(j.T @ j, np.einsum("ij,ik->jk", j, j))
    assert blas_threads() == before


def test_the_count_is_given_back_when_the_body_raises():
    before = blas_threads()
    with pytest.raises(RuntimeError), one_blas_thread():
        raise RuntimeError("inside")
    assert blas_threads() == before
