"""What a run records about its machine."""

import json

import torch

from activegeo.train.common import RUN_FILE, save_run
from activegeo.utils.machine import cpu_info, kernel_fingerprint, machine_facts
from activegeo.utils.precision import cpu_has_fast_bf16

CPUINFO = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC
flags\t\t: fpu sse avx2 avx512f avx512_bf16
bogomips\t: 4000.00

processor\t: 1
model name\t: Another CPU
flags\t\t: fpu
"""


def test_cpu_info_reads_the_first_cpu_s_model_and_flags(tmp_path):
    path = tmp_path / "cpuinfo"
    path.write_text(CPUINFO)
    model, flags = cpu_info(str(path))
    assert model == "AMD EPYC" and flags == {"fpu", "sse", "avx2", "avx512f", "avx512_bf16"}
    assert cpu_info(str(tmp_path / "missing")) == ("", frozenset())


def test_machine_facts_name_this_process_s_cpu_torch_and_threads():
    facts = machine_facts()
    assert facts["cpu"] == cpu_info()[0]
    assert facts["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert facts["torch"] == torch.__version__ and facts["threads"] == torch.get_num_threads()
    assert bool(facts["bf16_units"]) == cpu_has_fast_bf16()
    assert set(facts["bf16_units"]) <= {"amx_bf16", "avx512_bf16"}


def test_every_run_records_its_machine_beside_its_key(tmp_path):
    save_run(tmp_path, {"lr": 1.0}, {"key": "abc"}, world_size=1)
    run = json.loads((tmp_path / RUN_FILE).read_text())
    assert run["key"] == "abc" and run["world_size"] == 1 and run["machine"] == machine_facts()


def test_the_kernel_fingerprint_is_a_fixed_digest_per_operation():
    first = kernel_fingerprint()
    assert sorted(first) == ["bf16_conv", "bf16_matmul", "fp32_conv", "fp32_matmul"]
    assert all(len(v) == 12 and int(v, 16) >= 0 for v in first.values())
    assert kernel_fingerprint() == first  # seeded inputs, the same kernels: the same bits
    assert first["bf16_matmul"] != first["fp32_matmul"]  # bf16 rounds: another result
