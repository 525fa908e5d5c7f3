"""run.json's provenance: the CPU's identity, and where the code came from."""

from ckboo.report import provenance, report


def test_cpu_identity_names_family_model_stepping_and_the_widest_simd(tmp_path):
    cpu = "processor\t: {k}\ncpu family\t: 25\nmodel\t\t: 17\nstepping\t: 1\nflags\t\t: fpu {f}\n"
    info = tmp_path / "cpuinfo"
    info.write_text(cpu.format(k=0, f="sse4_2 avx avx2 avx512f") + "\n" + cpu.format(k=1, f="avx2"))
    assert provenance.cpu_identity(info) == {"family_model_stepping": "25/17/1", "simd": "avx512f"}
    info.write_text(cpu.format(k=0, f="sse4_2 avx2"))
    assert provenance.cpu_identity(info)["simd"] == "avx2"
    assert provenance.cpu_identity(tmp_path / "missing") == {}


def test_the_report_names_a_commit_or_the_installed_package():
    checkout = {"git": {"commit": "0123456789abcdef", "dirty": True}, "package": {"version": "0.1.0"}}
    assert report.code_source(checkout) == "commit `0123456789ab` (uncommitted changes)"
    installed = {"git": {"commit": None, "dirty": None},
                 "package": {"source": "installed package", "version": "0.1.0"}}
    assert report.code_source(installed) == "installed package ckboo 0.1.0"


def test_run_info_says_where_the_code_came_from():
    info = provenance.run_info(command="ckboo compare", seeds=[0], budgets={}, fmo=False,
                               wall_s={"total": 1.0}, files=[], exit_code=0)
    assert info["package"]["source"] in ("git checkout", "installed package")
    assert (info["git"]["commit"] is not None) == (info["package"]["source"] == "git checkout")
