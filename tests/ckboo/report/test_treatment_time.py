import pytest

from ckboo.report.treatment_time import DEFAULT_TIME_MODEL, PAPER_TABLE1, fit_paper_table1


def test_fit_of_paper_table1_gives_published_scale():
    assert len(PAPER_TABLE1) == 15
    fit = fit_paper_table1()
    assert fit.speed_mm_s == pytest.approx(20.0, abs=0.5)
    assert fit.per_node_s == pytest.approx(6.0, abs=0.5)
    assert all(24.0 - 1.0 <= v <= 30.0 for v in fit.fixed_min.values())
    assert fit.rms_residual_min < 1.5


def test_defaults_are_the_fit_rounded():
    fit = fit_paper_table1()
    m = DEFAULT_TIME_MODEL
    assert m.speed_mm_s == pytest.approx(fit.speed_mm_s, abs=0.05)
    assert m.per_node_s == pytest.approx(fit.per_node_s, abs=0.05)
    mean_fixed = sum(fit.fixed_min.values()) / 3
    assert m.fixed_min == pytest.approx(mean_fixed, abs=0.05)


def test_model_reproduces_paper_rows_within_3_minutes():
    fit = fit_paper_table1()
    m = DEFAULT_TIME_MODEL
    for patient, _method, nodes, mm, minutes in PAPER_TABLE1:
        pred = m.minutes(mm, nodes) - m.fixed_min + fit.fixed_min[patient]
        assert pred == pytest.approx(minutes, abs=3.0)


def test_monitor_units_replace_default_beam_on():
    m = DEFAULT_TIME_MODEL
    assert m.minutes(0, 0, monitor_units=12_000) == pytest.approx(m.minutes(0, 0))
    assert m.minutes(0, 0, monitor_units=0) == pytest.approx(m.setup_min)
    assert m.minutes(1200, 0) - m.minutes(0, 0) == pytest.approx(1.0)  # 1200 mm at 20 mm/s
