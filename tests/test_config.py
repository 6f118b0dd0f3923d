from __future__ import annotations

from pathlib import Path

import pytest

from mmtrack.config import TrackerConfig, config_from_dict, load_config
from mmtrack.errors import ConfigError

EXAMPLE = Path(__file__).resolve().parents[1] / "tracker.yaml"


def test_example_tracker_yaml_lists_the_defaults() -> None:
    assert load_config(EXAMPLE) == TrackerConfig()


def test_every_setting_is_in_the_example() -> None:
    import dataclasses

    import yaml

    example = yaml.safe_load(EXAMPLE.read_text())
    for section in dataclasses.fields(TrackerConfig):
        defaults = getattr(TrackerConfig(), section.name)
        assert set(example[section.name]) == {f.name for f in dataclasses.fields(defaults)}, section.name


@pytest.mark.parametrize(
    "text, message",
    [
        ("detection:\n  treshold: 40\n", "unknown key 'detection.treshold'"),
        ("detektion: {}\n", "unknown key 'detektion'"),
        ("smoother:\n  lag: fast\n", "smoother.lag must be a number"),
        ("smoother:\n  lag: -1\n", "smoother.lag must be > 0"),
        ("smoother:\n  robust_kernel: tukey\n", "smoother.robust_kernel must be one of cauchy, huber, geman_mcclure"),
        ("identification:\n  min_markers: 2\n", "identification.min_markers must be at least 3"),
        ("detection:\n  max_blobs: 2.5\n", "detection.max_blobs must be an integer"),
        ("detection:\n  threshold: 300\n", "detection.threshold must be 'auto' or a grey level"),
        ("tracking:\n  gate_probability: 1.5\n", "tracking.gate_probability must be between 0 and 1"),
        ("markers:\n  persistent_ids: yes please\n", "markers.persistent_ids must be true or false"),
        ("- 1\n", "expected a mapping of sections"),
        ("detection: [1, 2]\n", "detection must be a mapping"),
    ],
)
def test_bad_settings_are_refused_naming_the_key(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "tracker.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert message in str(info.value) and str(path) in str(info.value)


def test_smoother_none_and_fixed_threshold(tmp_path: Path) -> None:
    path = tmp_path / "tracker.yaml"
    path.write_text("smoother: none\ndetection:\n  threshold: 100\n  method: paper\n")
    config = load_config(path)
    assert not config.smoother.enabled
    assert config.detection.threshold == 100 and config.detection.method == "paper"


def test_every_non_finite_number_is_refused() -> None:
    """A NaN passes every comparison and silently disables what it feeds (0 % tracked, no smoother)."""
    import dataclasses

    checked = 0
    for section in dataclasses.fields(TrackerConfig):
        for setting in dataclasses.fields(section.default_factory):
            default = getattr(section.default_factory(), setting.name)
            if isinstance(default, bool) or not isinstance(default, float):
                continue
            for value in (float("nan"), float("inf"), float("-inf")):
                with pytest.raises(ConfigError, match=f"{section.name}.{setting.name}"):
                    config_from_dict({section.name: {setting.name: value}})
            checked += 1
    assert checked >= 20


@pytest.mark.parametrize("section, low, high, values", [
    ("detection", "min_area", "max_area", (50, 20)),
    ("matching", "min_depth", "max_depth", (3.0, 2.0)),
])
def test_bounds_that_cross_are_refused(section: str, low: str, high: str, values: tuple) -> None:
    with pytest.raises(ConfigError, match=f"{section}.{low} .* is above {section}.{high}"):
        config_from_dict({section: {low: values[0], high: values[1]}})
    config_from_dict({section: {low: values[1], high: values[0]}})  # the right way round is fine
