"""Option fields: types and ranges checked once, errors naming the field, TOML values."""

from dataclasses import dataclass

import pytest

from mocap.options import OptionError, convert, option, toml_value, validate


@dataclass(frozen=True)
class Demo:
    tol_px: float = option(2.0, "tolerance, px", gt=0.0)
    views: int = option(2, "fewest views", ge=2)
    loss: str = option("huber", "robust loss", choices=("huber", "none"))
    offsets_m: tuple[float, ...] = option((0.0, 0.5, 1.0), "offsets, m", min_len=3, increasing=True)
    radius_m: float | None = option(None, "radius, m (None: off)", gt=0.0, config=False)

    def __post_init__(self):
        validate(self)


@pytest.mark.parametrize("kwargs, match", [
    ({"tol_px": 0.0}, "tol_px must be greater than 0.0"),
    ({"views": 1}, "views must be at least 2"),
    ({"views": True}, "views must be an integer"),
    ({"loss": "l1"}, "loss must be one of 'huber', 'none'"),
    ({"offsets_m": (0.0, 1.0)}, "offsets_m needs at least 3 values"),
    ({"offsets_m": (0.0, 1.0, 0.5)}, "offsets_m must be increasing"),
    ({"radius_m": -1.0}, "radius_m must be greater than 0.0"),
])
def test_bad_values_name_the_field(kwargs, match):
    with pytest.raises(OptionError, match=match) as e:
        Demo(**kwargs)
    assert e.value.key == next(iter(kwargs))
    assert str(e.value.under("demo.")).startswith(f"demo.{e.value.key} ")


def test_good_values_and_conversions():
    assert Demo(radius_m=0.01).radius_m == 0.01
    assert convert("k", 3, float) == 3.0 and isinstance(convert("k", 3, float), float)
    assert convert("k", [1, 2], tuple[float, ...]) == (1.0, 2.0)
    assert convert("k", None, float | None) is None
    for raw, tp in ((float("nan"), float), (True, float), ("2", int), ([1], str)):
        with pytest.raises(OptionError, match="k must be"):
            convert("k", raw, tp)
    assert toml_value((1.0, "a", True)) == '[1.0, "a", true]'
    assert toml_value(1e-10) == "1e-10"
