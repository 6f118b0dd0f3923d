"""fast_init: frozen dataclasses whose __init__ writes the instance's dict, and behave as before."""

from __future__ import annotations

import dataclasses
import inspect
import pickle
from dataclasses import dataclass, field

import numpy as np
import pytest

from mmtrack.associate import AssociatedFrame, Association, Refitted
from mmtrack.estimate import PoseEstimate
from mmtrack.identify import Hypothesis, Identification
from mmtrack.match import StereoMatches
from mmtrack.observation import BodyObservation, MarkerCorrections
from mmtrack.pipeline import FrameMeasurement
from mmtrack.pose import PoseFit, StereoObservations
from mmtrack.records import fast_init
from mmtrack.tracking import Followed
from mmtrack.triangulate import MarkerPoints


def _plain_and_fast():
    """The same frozen dataclass twice, once with the dataclass's own __init__ and once with fast_init's."""
    def make():
        @dataclass(frozen=True)
        class Record:
            name: str
            value: float
            markers: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
            kind: str = "frame"
        return Record
    return make(), fast_init(make())


def _values(record) -> dict:
    return {f.name: np.asarray(getattr(record, f.name)).tolist() for f in dataclasses.fields(record)}


def test_fast_init_builds_what_the_dataclass_builds() -> None:
    plain, fast = _plain_and_fast()
    for args, kwargs in ((("a", 1.0), {}), (("a", 1.0, np.arange(3)), {"kind": "filtered"}),
                         ((), {"kind": "x", "value": 2.0, "name": "b"})):
        a, b = plain(*args, **kwargs), fast(*args, **kwargs)
        assert _values(a) == _values(b)
        assert repr(a).replace(plain.__qualname__, "R") == repr(b).replace(fast.__qualname__, "R")
    # a default factory gives each instance its own object, as the dataclass's does
    assert fast("a", 1.0).markers is not fast("a", 1.0).markers
    assert str(inspect.signature(fast.__init__)) == str(inspect.signature(plain.__init__))


def test_fast_init_keeps_the_record_frozen_and_copyable() -> None:
    _, fast = _plain_and_fast()
    record = fast("a", 1.0, np.arange(2))
    with pytest.raises(dataclasses.FrozenInstanceError):
        record.value = 2.0  # type: ignore[misc]
    changed = dataclasses.replace(record, value=3.0)
    assert (changed.name, changed.value, changed.kind) == ("a", 3.0, "frame")
    assert record.value == 1.0


def test_fast_init_records_pickle() -> None:
    estimate = PoseEstimate("b", 1.5, np.array([0.1, 0.2, 1.0]), np.array([0.0, 0.0, 0.0, 1.0]), np.eye(6), True)
    again = pickle.loads(pickle.dumps(estimate))
    assert again.body == "b" and again.t == 1.5 and again.kind == "frame"
    np.testing.assert_array_equal(again.covariance, np.eye(6))
    np.testing.assert_array_equal(again.markers, np.zeros(0, int))


@pytest.mark.parametrize("record", [PoseEstimate, BodyObservation, MarkerCorrections, StereoObservations, PoseFit,
                                    Association, AssociatedFrame, Refitted, Followed, FrameMeasurement, Hypothesis,
                                    Identification, MarkerPoints, StereoMatches])
def test_pipeline_records_take_their_fields_as_arguments(record) -> None:
    """Each record's __init__ takes its fields in order, with their defaults: what dataclass's would take."""
    parameters = list(inspect.signature(record.__init__).parameters.values())[1:]
    record_fields = dataclasses.fields(record)
    assert [p.name for p in parameters] == [f.name for f in record_fields]
    for parameter, record_field in zip(parameters, record_fields, strict=True):
        if record_field.default is not dataclasses.MISSING:
            assert parameter.default is record_field.default
        elif record_field.default_factory is dataclasses.MISSING:
            assert parameter.default is inspect.Parameter.empty
    assert record.__init__.__module__ == record.__module__


def test_fast_init_refuses_what_it_cannot_build() -> None:
    @dataclass
    class Mutable:
        value: float

    @dataclass(frozen=True)
    class Checked:
        value: float

        def __post_init__(self) -> None:
            pass

    @dataclass(frozen=True, slots=True)
    class Slotted:
        value: float

    @dataclass(frozen=True)
    class KeywordOnly:
        value: float = field(kw_only=True)

    @dataclass(frozen=True)
    class Computed:
        value: float
        derived: float = field(init=False, default=0.0)

    for cls in (Mutable, Checked, Slotted, KeywordOnly, Computed):
        with pytest.raises(TypeError):
            fast_init(cls)
