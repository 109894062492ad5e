"""Cohort runner: seeds, thickness rules, records without wall times, folder checks."""

import json
import math
from dataclasses import asdict

import numpy as np
import pytest

from phantomgen.population.cohort import (
    CohortError,
    patient_seeds,
    run_cohort,
    split_wall_clock,
    thickness_for,
)
from phantomgen.population.spec import parse_spec
from templates.cohort import CohortSubjects

MINIMAL = "[cohort]\nsize = 3\nseed = 11\n"


def _subjects(**fields) -> CohortSubjects:
    """The spec's default [subject] table with ``fields`` changed."""
    from phantomgen.population.spec import SubjectSection

    return CohortSubjects(**{**asdict(SubjectSection()), **fields})


def test_patient_seeds_depend_on_cohort_seed_and_index_only():
    a = patient_seeds(5, 17)
    assert a == patient_seeds(5, 17)  # no hidden state
    # the same as the 18th child of SeedSequence(5).spawn(n), whatever n is
    child = np.random.SeedSequence(5).spawn(40)[17]
    names = ["subject_seed", "image_seed", "lesion_seed"]
    assert a == dict(zip(names, map(int, child.generate_state(3)), strict=True))
    # the lesion seed came later: the first two are the words they were before it
    assert list(a.values())[:2] == list(map(int, child.generate_state(2)))
    seeds = {tuple(patient_seeds(5, i).values()) for i in range(200)}
    assert len(seeds) == 200
    assert patient_seeds(6, 17) != a


def _draw(birads="b", q=0.5):
    return {"birads": birads, "volume_quantile": q}


def test_thickness_rules():
    victre = parse_spec(MINIMAL + "[compression]\nthickness = 'density_class'\n")
    assert [thickness_for(victre, _draw(c))[0] for c in "abcd"] == [60.0, 55.0, 45.0, 35.0]
    yaffe = parse_spec(MINIMAL)  # the default rule
    assert thickness_for(yaffe, _draw(q=0.5)) == (pytest.approx(59.0), None)
    # one standard deviation above the median volume: 59 + 16 mm
    assert thickness_for(yaffe, _draw(q=0.5 * math.erfc(-1 / math.sqrt(2))))[0] == (
        pytest.approx(75.0)
    )
    assert thickness_for(yaffe, _draw(q=1e-9))[0] == 20.0  # clipped to clinical thicknesses
    assert thickness_for(yaffe, _draw(q=1 - 1e-12))[0] == 80.0
    fixed = parse_spec(MINIMAL + "[compression]\nthickness = 'fixed'\nthickness_mm = 42\n")
    assert thickness_for(fixed, _draw()) == (42.0, None)
    force = parse_spec(MINIMAL + "[compression]\nthickness = 'force'\nforce_n = 90\n")
    assert thickness_for(force, _draw()) == (None, 90.0)


def test_split_wall_clock_moves_every_timing_and_keeps_the_rest():
    doc = {
        "a": 1,
        "timings": {"x_s": 2.0},
        "fe": {"wall_time_s": 3.0, "force": 40.0, "steps": [{"timings": 1}, {"n": 2}]},
    }
    kept, moved = split_wall_clock(doc)
    assert kept == {"a": 1, "fe": {"force": 40.0, "steps": [{}, {"n": 2}]}}
    assert moved == {
        "timings": {"x_s": 2.0},
        "fe": {"wall_time_s": 3.0, "steps": {"0": {"timings": 1}}},
    }


def test_subject_draws_are_seeded_and_respect_the_spec():
    subjects = _subjects(generator="synthetic", volume_ml=(300.0, 900.0))
    a = subjects.draw(123)
    assert a == subjects.draw(123)
    draws = [subjects.draw(s) for s in range(300)]
    v = np.array([d["volume_ml"] for d in draws])
    assert v.min() >= 300.0 and v.max() <= 900.0
    assert all(0.0 < d["volume_quantile"] < 1.0 for d in draws)
    dense = _subjects(size_density="birads", birads_mix={"d": 1.0})
    assert {dense.draw(s)["birads"] for s in range(50)} == {"d"}
    mix = _subjects(size_density="birads", birads_mix={"a": 1.0, "c": 3.0})
    classes = [mix.draw(s)["birads"] for s in range(400)]
    assert set(classes) == {"a", "c"}
    assert 0.68 < classes.count("c") / 400 < 0.82  # 3 : 1


def test_cohort_folder_checks(tmp_path):
    spec = parse_spec(MINIMAL)
    subjects = CohortSubjects(**asdict(spec.subject))
    with pytest.raises(CohortError, match="--only 3: the cohort has patients 0-2"):
        run_cohort(spec, tmp_path / "a", subjects, only=[3])
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(CohortError, match="not a cohort folder"):
        run_cohort(spec, other, subjects)
    # a folder holding this cohort: refused without --resume, and refused for another spec
    from phantomgen.population.cohort import COHORT_RECORD, spec_digest

    done = tmp_path / "done"
    done.mkdir()
    from phantomgen.core.version import __version__

    record = {"digest": spec_digest(spec), "software": {"phantomgen": __version__}}
    (done / COHORT_RECORD).write_text(json.dumps(record))
    with pytest.raises(CohortError, match="add --resume"):
        run_cohort(spec, done, subjects)
    with pytest.raises(CohortError, match="another spec"):
        run_cohort(parse_spec("[cohort]\nsize = 3\nseed = 12\n"), done, subjects, resume=True)
    # what does not change a patient does not change the digest: size, name, [execution]
    grown = parse_spec("[cohort]\nsize = 9\nseed = 11\nname = 'x'\n[execution]\nretries = 5\n")
    assert spec_digest(grown) == spec_digest(spec)
    assert spec_digest(parse_spec(MINIMAL + "[imaging]\ndbt_binning = 4\n")) != spec_digest(spec)
    (done / COHORT_RECORD).write_text(json.dumps({**record, "software": {"phantomgen": "0.0.1"}}))
    with pytest.raises(CohortError, match="made by phantomgen 0.0.1"):
        run_cohort(spec, done, subjects, resume=True)
    with pytest.raises(CohortError, match="is a file"):
        run_cohort(spec, tmp_path / "other" / "notes.txt", subjects)
    with pytest.raises(CohortError, match="--only lists no patient"):
        run_cohort(spec, tmp_path / "b", subjects, only=[])


def test_a_birads_class_outside_the_glandular_range_is_refused():
    from templates.sampling import SamplingError

    with pytest.raises(SamplingError, match="class 'a'.*glandular_fraction = \\[0.05, 0.6\\]"):
        _subjects(size_density="birads", glandular_fraction=(0.05, 0.6))
    _subjects(size_density="birads", glandular_fraction=(0.05, 0.6), birads_mix={"b": 1.0})


def test_reachable_thickness_clips_a_rule_into_what_the_breast_allows(nested_phantom):
    from phantomgen.population.cohort import reachable_thickness

    # the outer ellipsoid is 80 mm tall along the CC paddle normal (z)
    assert reachable_thickness(nested_phantom, "cc", 35.0) == (35.0, pytest.approx(80.0, 1e-3))
    assert reachable_thickness(nested_phantom, "cc", 90.0)[0] == pytest.approx(0.95 * 80.0, 1e-3)
    assert reachable_thickness(nested_phantom, "cc", 10.0)[0] == pytest.approx(20.2)


class _FailingSubjects:
    def draw(self, seed):
        return {"seed": seed, "birads": "b", "volume_quantile": 0.5}

    def make(self, draw):
        from phantomgen.core.errors import PhantomgenError

        raise PhantomgenError("no such breast")


def test_a_named_error_is_a_failed_patient_not_a_crash(tmp_path):
    from phantomgen.population.cohort import PATIENTS, run_patient

    spec = parse_spec(MINIMAL)
    got = run_patient(spec, 1, str(tmp_path), _FailingSubjects())
    assert got == {
        "id": "patient-0001",
        "index": 1,
        "status": "failed",
        "error": "PhantomgenError: no such breast",
    }
    assert list((tmp_path / PATIENTS).iterdir()) == []  # its temporary folder is gone


def test_stale_temporaries_go_but_a_held_lease_keeps_its_folder(tmp_path):
    import fcntl
    import os

    from phantomgen.population.cohort import PATIENTS, _remove_stale_temporaries

    root = tmp_path / PATIENTS
    root.mkdir()
    live, dead, orphan = (root / f".patient-000{i}.tmp-h-1-ab" for i in range(3))
    for folder in (live, dead, orphan):
        folder.mkdir()
        (folder / "x").write_text("partial")
    for folder in (live, dead):
        folder.with_name(folder.name + ".lease").touch()
    fd = os.open(live.with_name(live.name + ".lease"), os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)  # a live attempt
    try:
        _remove_stale_temporaries(tmp_path)
    finally:
        os.close(fd)
    assert sorted(p.name for p in root.iterdir()) == [live.name, live.name + ".lease"]


def test_run_patient_keeps_a_complete_folder_and_names_a_foreign_one(tmp_path):
    from phantomgen.population.cohort import PATIENTS, run_patient

    spec = parse_spec(MINIMAL)
    done = tmp_path / PATIENTS / "patient-0000"
    done.mkdir(parents=True)
    (done / "patient.json").write_text(json.dumps({"id": "patient-0000", "status": "ok"}))
    # a rescheduled task returns the first attempt's patient; nothing is drawn or made
    assert run_patient(spec, 0, str(tmp_path), _FailingSubjects()) == {
        "id": "patient-0000",
        "status": "ok",
    }
    (tmp_path / PATIENTS / "patient-0001").mkdir()
    got = run_patient(spec, 1, str(tmp_path), _FailingSubjects())
    assert got["status"] == "failed" and "exists without patient.json" in got["error"]
