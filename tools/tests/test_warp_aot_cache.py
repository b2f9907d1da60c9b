"""tools/gpu/warp_aot_cache.py: the launches it records and the cubins it writes where Warp's loader on an sm_90
device looks for them (NVRTC runs here without a GPU)."""

from pathlib import Path

import pytest
import warp as wp
from conftest import load_script


@wp.kernel
def scale_by_two(a: wp.array(dtype=float)):
    a[wp.tid()] *= 2.0


@pytest.fixture(scope="module")
def aot():
    return load_script("warp_aot_cache")


def test_launches_are_recorded_with_their_cuda_block_size(aot, monkeypatch):
    monkeypatch.setattr(wp, "launch", wp.launch)  # restored after the test
    monkeypatch.setattr(wp, "launch_tiled", wp.launch_tiled)
    seen = aot.record_launches(wp)
    a = wp.ones(8, dtype=float, device="cpu")
    wp.launch(scale_by_two, dim=8, inputs=[a], device="cpu")
    wp.launch(scale_by_two, dim=8, inputs=[a], device="cpu", block_dim=64)
    wp.launch(scale_by_two, dim=8, inputs=[a], device="cpu")
    assert a.numpy().tolist() == [8.0] * 8  # the wrapped launches still run
    module = scale_by_two.module
    assert sorted(block for m, block in seen.values() if m is module) == [64, 256]


def test_a_variant_lands_where_an_sm90_device_loads_it(aot):
    module = scale_by_two.module
    default = module.options["block_dim"]
    aot.compile_variant(wp, module, 64, 90)
    assert module.options["block_dim"] == default
    ident = module.get_module_identifier(64)
    assert ident != module.get_module_identifier(256)  # the block size is part of the key
    cubin = Path(wp.config.kernel_cache_dir) / ident / f"{ident}.sm90.cubin"
    assert cubin.exists() and cubin.stat().st_size > 0
