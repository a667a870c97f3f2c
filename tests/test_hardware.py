"""'auto' compute dtype: resolution from CPU flags and backend, recorded in config.json, kept on resume."""

import json

import pytest

from lfa_jax import config as config_lib
from lfa_jax import hardware, presets
from lfa_jax.nets import networks as nets

# /proc/cpuinfo excerpts of the two kinds of machine (flags shortened to the ones that matter and a few more).
XEON_NO_BF16 = """processor\t: 0
vendor_id\t: GenuineIntel
model name\t: Intel(R) Xeon(R) CPU @ 2.00GHz
flags\t\t: fpu sse sse2 avx avx2 fma avx512f avx512dq avx512cd avx512bw avx512vl
"""
XEON_AMX = """processor\t: 0
vendor_id\t: GenuineIntel
model name\t: Intel(R) Xeon(R) Platinum 8480+
flags\t\t: fpu sse sse2 avx avx2 avx512f avx512_vnni avx512_bf16 amx_bf16 amx_tile amx_int8
"""
ZEN4 = """model name\t: AMD EPYC 9654 96-Core Processor
flags\t\t: sse sse2 avx avx2 avx512f avx512_vnni avx512_bf16
"""


@pytest.fixture
def fake_cpu(monkeypatch):
  """Makes this machine look like the given cpuinfo text on the given backend."""
  def use(text, backend="cpu"):
    monkeypatch.setattr(hardware, "read_cpuinfo", lambda path=hardware.CPUINFO: text)
    monkeypatch.setattr(hardware, "default_backend", lambda: backend)
    hardware.resolve_here.cache_clear()
  yield use
  hardware.resolve_here.cache_clear()


def test_cpuinfo_parsing():
  assert hardware.cpu_model(XEON_NO_BF16) == "Intel(R) Xeon(R) CPU @ 2.00GHz"
  assert hardware.relevant_flags(hardware.cpu_flags(XEON_NO_BF16)) == ("avx512f",)
  assert hardware.relevant_flags(hardware.cpu_flags(XEON_AMX)) == hardware.RELEVANT_FLAGS
  assert hardware.native_bf16(hardware.cpu_flags(XEON_NO_BF16)) is False
  assert hardware.native_bf16(hardware.cpu_flags(XEON_AMX)) is True
  assert hardware.native_bf16(hardware.cpu_flags(ZEN4)) is True
  assert hardware.cpu_flags(None) is None and hardware.native_bf16(None) is None


@pytest.mark.parametrize("text,dtype", [(XEON_NO_BF16, "float32"), (XEON_AMX, "bfloat16"), (ZEN4, "bfloat16")])
def test_auto_resolves_from_cpu_flags(fake_cpu, text, dtype):
  fake_cpu(text)
  assert hardware.resolve_compute_dtype("auto") == dtype
  assert hardware.resolve_compute_dtype("float32") == "float32"
  assert hardware.resolve_compute_dtype("bfloat16") == "bfloat16"


@pytest.mark.parametrize("backend", ["gpu", "tpu"])
def test_auto_is_bf16_on_an_accelerator(fake_cpu, backend):
  fake_cpu(XEON_NO_BF16, backend)
  assert hardware.resolve_compute_dtype("auto") == "bfloat16"
  assert hardware.choose_dtype(backend, None) == ("bfloat16", f"{backend} backend")


def test_unreadable_flags_fall_back_to_a_probe():
  assert hardware.choose_dtype("cpu", None, probe=lambda: 2.0)[0] == "bfloat16"
  assert hardware.choose_dtype("cpu", None, probe=lambda: 1.05)[0] == "float32"
  arm = hardware.cpu_flags("Features\t: fp asimd bf16\n")
  assert hardware.choose_dtype("cpu", arm, probe=lambda: 1.0)[0] == "float32"


def test_describe_names_the_cpu_and_says_when_bf16_is_not_native():
  line = hardware.describe(XEON_NO_BF16, backend="cpu")
  assert "Intel(R) Xeon(R) CPU @ 2.00GHz" in line and "avx512f" in line and "NO native bf16" in line
  assert "native bf16" in hardware.describe(XEON_AMX, backend="cpu")
  assert "amx_bf16" in hardware.describe(XEON_AMX, backend="cpu")


def test_validate_accepts_auto_and_make_spec_resolves_it(fake_cpu):
  c = config_lib.default_config()
  c.net.compute_dtype = "auto"
  config_lib.validate(c)
  fake_cpu(XEON_NO_BF16)
  assert nets.make_spec((96, 96, 1), nets.ActionSpec("discrete", 2), c).compute_dtype == "float32"
  fake_cpu(XEON_AMX)
  assert nets.make_spec((96, 96, 1), nets.ActionSpec("discrete", 2), c).compute_dtype == "bfloat16"
  c.net.compute_dtype = "float16"
  with pytest.raises(ValueError, match="'auto'"):
    config_lib.validate(c)


def test_cpu_configs_default_to_auto():
  for name in ("takecover,cpu", "carracing,cpu", "defendline,cpu"):
    assert presets.load_config_file(name).net.compute_dtype == "auto"


def test_resolve_config_records_the_machine_and_keeps_a_saved_dtype(fake_cpu, tmp_path):
  c = config_lib.default_config()
  c.net.compute_dtype = "auto"
  fake_cpu(XEON_NO_BF16)
  r = hardware.resolve_config(c, tmp_path)
  assert r.net.compute_dtype == "float32" and c.net.compute_dtype == "auto"  # a copy
  assert "Intel(R) Xeon(R) CPU @ 2.00GHz" in r.log.machine and "NO native bf16" in r.log.machine
  (tmp_path / "config.json").write_text(json.dumps(r.to_dict(), default=list))
  assert hardware.resolve_config(c, tmp_path).net.compute_dtype == "float32"
  fake_cpu(XEON_AMX)  # no checkpoint yet: a fresh workdir, 'auto' picks again
  assert hardware.resolve_config(c, tmp_path).net.compute_dtype == "bfloat16"
  (tmp_path / "checkpoints" / "512").mkdir(parents=True)
  fake_cpu(XEON_AMX)  # resumed on a bf16 machine: 'auto' keeps the saved float32
  assert hardware.resolve_config(c, tmp_path).net.compute_dtype == "float32"
  assert hardware.resolve_config(c, tmp_path / "new").net.compute_dtype == "bfloat16"
  c.net.compute_dtype = "bfloat16"  # an explicit dtype overrides the saved one
  assert hardware.resolve_config(c, tmp_path).net.compute_dtype == "bfloat16"


def test_the_loop_writes_the_resolved_dtype_and_a_resumed_run_keeps_it(fake_cpu, tmp_path):
  from lfa_jax import agents
  from lfa_jax.run import loop

  c = presets.load_config_file("smoke")
  c.net.compute_dtype = "auto"
  c.train.pretrain_steps, c.train.total_steps = 512, 1024  # one Stage 2 rollout
  c.eval.episodes = 2
  c.train.pretrain_epochs = 1
  c.log.checkpoint_every = 512
  wd = tmp_path / "run"
  fake_cpu(XEON_NO_BF16)
  loop.train(agents.make_agent, c, str(wd), progress=False)
  for path in (wd / "config.json", wd / f"seed_{c.seed}" / "config.json"):  # the run's and its seed's
    saved = json.loads(path.read_text())
    assert saved["net"]["compute_dtype"] == "float32" and "Intel(R) Xeon(R) CPU @ 2.00GHz" in saved["log"]["machine"]
  fake_cpu(XEON_AMX)
  t = loop.Loop(agents.make_agent, c, str(wd), progress=False)
  try:
    assert t.resumed_from is not None
    assert t.config.net.compute_dtype == "float32" and t.agent.spec.compute_dtype == "float32"
    assert all(sc.net.compute_dtype == "float32" for sc in t.agent.configs)
  finally:
    t._close()  # pylint: disable=protected-access
  for path in (wd / "config.json", wd / f"seed_{c.seed}" / "config.json"):
    saved = json.loads(path.read_text())
    assert saved["net"]["compute_dtype"] == "float32" and "Platinum 8480+" in saved["log"]["machine"]


def test_benchmark_header_warns_only_without_native_bf16():
  plain = hardware.header_lines(XEON_NO_BF16, backend="cpu")
  assert plain[0].startswith("machine: Intel(R) Xeon(R) CPU @ 2.00GHz") and "no native bf16" in plain[1]
  assert len(hardware.header_lines(XEON_AMX, backend="cpu")) == 1
  assert len(hardware.header_lines(XEON_NO_BF16, backend="gpu")) == 1
