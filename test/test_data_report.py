"""synth-report statistics, and the benchmark-hardness property: trivial matchers fall from set #1 to #4."""
import numpy as np
import pytest

from objcd_ros.data import DatasetWriter, SynthConfig, generate_location, load_dataset
from objcd_ros.data.report import compute_report, format_report

CFG = SynthConfig(width=256, height=128, min_area=20)


@pytest.fixture(scope="module")
def report_and_samples(tmp_path_factory):
    root = tmp_path_factory.mktemp("rep")
    samples = [s for loc in range(4) for s in generate_location(0, loc, (1, 4), CFG)]
    with DatasetWriter(root) as w:
        for s in samples:
            w.write(s)
    ds = load_dataset(root)
    return compute_report(ds), samples, ds


def test_report_counts_match_the_samples(report_and_samples):
    stats, samples, ds = report_and_samples
    assert list(stats) == ["all", "#1", "#4"]
    allst = stats["all"]
    assert allst.pairs == len(samples)
    assert allst.objects == [n for s in samples for n in (len(s.boxes0), len(s.boxes1))]
    assert allst.changed == sum(int(s.changed0.sum() + s.changed1.sum()) for s in samples)
    assert allst.matched_pairs == sum(len(s.matches) for s in samples)
    assert sum(allst.categories.values()) == sum(allst.objects)
    text = format_report(stats, ds.categories)
    assert text.count("\n| #") == 6 and "| car |" in text  # three per-set tables


def test_trivial_matchers_fall_from_set1_to_set4(report_and_samples):
    stats = report_and_samples[0]
    s1, s4 = stats["#1"], stats["#4"]
    assert s1.centre.value > 0.6 and s4.centre.value < 0.3
    assert s1.histogram.value - s4.histogram.value > 0.05
    # the look-alike benchmark: appearance NN falls, the epipolar term wins some of it back
    assert s1.nn.value - s4.nn.value > 0.03 and s4.enn.value > s4.nn.value
    assert s4.ambiguity > s1.ambiguity
    # more objects are seen in one view only at large viewpoint changes
    frac = lambda st: st.unmatched / (st.unmatched + st.matched_pairs)  # noqa: E731
    assert frac(s4) > frac(s1)
