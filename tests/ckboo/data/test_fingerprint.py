from ckboo.core.paths import DATA_ROOT
from ckboo.data.fingerprint import fingerprint, instance_files, reevaluates, relative


def test_fingerprint_follows_names_and_bytes_of_the_set(tmp_path):
    (tmp_path / "a.json").write_text('{"x": 1}')
    (tmp_path / "b.json").write_text('{"x": 2}')
    (tmp_path / "best_known.csv").write_text("not an instance")
    first = fingerprint(tmp_path)
    assert len(first) == 64 and [f.name for f in instance_files(tmp_path)] == ["a.json", "b.json"]
    (tmp_path / "best_known.csv").write_text("changed, still not an instance")
    assert fingerprint(tmp_path) == first
    (tmp_path / "b.json").write_text('{"x": 3}')
    assert fingerprint(tmp_path) != first
    (tmp_path / "b.json").write_text('{"x": 2}')
    assert fingerprint(tmp_path) == first
    (tmp_path / "b.json").rename(tmp_path / "c.json")
    assert fingerprint(tmp_path) != first
    assert fingerprint(tmp_path / "a.json") != fingerprint(tmp_path)
    assert fingerprint(tmp_path / "missing.json") == ""


def test_relative_paths_are_repository_relative():
    assert relative(DATA_ROOT / "instances" / "validation") == "instances/validation"


def test_a_row_reevaluates_only_on_the_instance_it_was_made_on():
    from ckboo.core.objective import evaluate
    from ckboo.data.generator import GeneratorConfig, random_instance

    cfg = GeneratorConfig(n_beam_nodes=20, n_beams=5)
    inst, other = random_instance(1, cfg), random_instance(2, cfg)
    seq = [int(b) for b in inst.beam_nodes[:5]]
    text, obj = " ".join(map(str, seq)), evaluate(inst, seq).total
    assert reevaluates(inst, text, obj)
    assert not reevaluates(other, text, obj)  # another version of the "same" instance
    assert not reevaluates(inst, text, obj + 1e-6)
    assert not reevaluates(inst, "999 1 2 3 4", obj) and not reevaluates(inst, "", obj)


def test_best_known_rows_count_only_for_the_files_they_were_made_on(tmp_path):
    from ckboo.core.instance import save_instance
    from ckboo.core.objective import evaluate
    from ckboo.data.fingerprint import current_best_known, current_rows
    from ckboo.data.generator import GeneratorConfig, random_instance

    cfg = GeneratorConfig(n_beam_nodes=20, n_beams=5)
    rows = ["instance,objective,method,sequence,bound"]
    for k in (1, 2):
        inst = random_instance(k, cfg).with_changes(name=f"val-{k:03d}")
        seq = [int(b) for b in inst.beam_nodes[:5]]
        rows.append(f"{inst.name},{evaluate(inst, seq).total!r},ils,{' '.join(map(str, seq))},")
        save_instance(inst if k == 1 else random_instance(7, cfg).with_changes(name=inst.name),
                      tmp_path / f"{inst.name}.json")  # val-002's file changed since
    (tmp_path / "best_known.csv").write_text("\n".join(rows) + "\n")
    known = current_best_known(tmp_path / "best_known.csv")
    assert list(known) == ["val-001"]
    assert current_best_known(tmp_path / "missing.csv") == {}
    # with the instances given (best_known.py --reuse): those decide, not the files beside
    given = {"val-002": random_instance(2, cfg).with_changes(name="val-002")}
    assert [r["instance"] for r in current_rows(tmp_path / "best_known.csv", given)] == ["val-002"]


def test_table1_best_known_takes_the_best_current_row_and_never_the_clinical_plan(tmp_path):
    from ckboo.core.instance import save_instance
    from ckboo.core.objective import evaluate
    from ckboo.data.fingerprint import table1_best_known
    from ckboo.data.generator import GeneratorConfig, random_instance

    inst = random_instance(3, GeneratorConfig(n_beam_nodes=20, n_beams=5)).with_changes(name="p1")
    f = save_instance(inst, tmp_path / "p1.json")
    seqs = [[int(b) for b in inst.beam_nodes[i:i + 5]] for i in (0, 5, 10)]
    (lo, lo_obj), (mid, mid_obj), (hi, hi_obj) = sorted(
        ((s, evaluate(inst, s).total) for s in seqs), key=lambda p: p[1])

    def text(seq):
        return " ".join(map(str, seq))

    rows = ["instance,method,objective,sequence",
            f"p1,ils,{hi_obj!r},{text(hi)}",
            f"p1,heuristic,{mid_obj!r},{text(mid)}",
            f"p1,stale,{mid_obj - 1.0!r},{text(hi)}",  # made on another version of the file
            f"p1,clinical,{lo_obj!r},{text(lo)}",  # valid, lowest, but another problem
            "p1,failed,,"]
    (tmp_path / "table1.csv").write_text("\n".join(rows) + "\n")
    assert table1_best_known(tmp_path / "table1.csv", [f]) == {"p1": mid_obj}
    assert table1_best_known(tmp_path / "missing.csv", [f]) == {}
