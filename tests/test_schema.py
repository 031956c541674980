"""Parameters declared once on their fields (tvsjax._param / tvsjax.schema): conversion, checks,
units and the generated reference."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tvsjax import schema
from tvsjax._errors import UserError
from tvsjax.controller import ControllerParams
from tvsjax.driver import DriverParams
from tvsjax.dynamics import PlantParams
from tvsjax.steering import SteeringParams


@pytest.mark.parametrize("tree", [PlantParams.per22(), DriverParams.default(),
                                  SteeringParams.per22(), ControllerParams.per22(),
                                  ControllerParams.preset("per22_march")],
                         ids=["plant", "driver", "steering", "controller", "march"])
def test_defaults_satisfy_their_own_declarations(tree):
    """Every default lies in its allowed and plausible range (a declaration that contradicts
    its own default is a typo in the declaration)."""
    leaves = list(schema.leaf_specs(tree))
    assert leaves
    schema.check_tree(tree)
    for leaf in leaves:
        assert leaf.spec.unit, f"{leaf.name} has no unit"
        if leaf.spec.plausible is not None:
            lo, hi = leaf.spec.plausible
            assert lo < hi


def test_per_wheel_and_dtype_conversion():
    p = PlantParams(mu_road=0.5, mass=300)
    assert p.mu_road.shape == (4,) and np.all(np.asarray(p.mu_road) == 0.5)
    assert p.mass.dtype == jnp.float32 and p.mass.shape == ()
    with jax.enable_x64(True):
        assert PlantParams().mass.dtype == jnp.float64
    # under vmap the converter sees tracers and keeps them
    out = jax.vmap(lambda m: PlantParams(mass=m).mass * 2)(jnp.arange(3.0))
    np.testing.assert_array_equal(out, [0.0, 2.0, 4.0])


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"mass": -1.0}, "PlantParams.mass = -1.0 kg is outside the allowed range (0, inf) kg"),
        ({"mass": 296000.0}, "outside the plausible range [100, 1000] kg"),
        ({"eta_m": 1.2}, "PlantParams.eta_m = 1.2 is outside the allowed range (0, 1]"),
        ({"mu_road": (0.5, 0.5, np.nan, 0.5)}, "PlantParams.mu_road = [0.5, 0.5, nan, 0.5]: must"),
        ({"mu_road": 0.0}, "PlantParams.mu_road = [0.0, 0.0, 0.0, 0.0] is outside the allowed"),
    ],
)
def test_check_names_key_value_unit_and_range(kwargs, needle):
    with pytest.raises(UserError) as exc:
        PlantParams(**kwargs).check()
    assert needle in str(exc.value), str(exc.value)


def test_widening_replaces_only_the_plausible_range():
    heavy = PlantParams(mass=2000.0)
    with pytest.raises(UserError, match=r'\[ranges\] "car.mass"'):
        schema.check_tree(heavy, "car.", range_prefix="car.")
    schema.check_tree(heavy, "car.", widen={"mass": (50.0, 5000.0)})
    with pytest.raises(UserError, match="allowed range"):
        schema.check_tree(PlantParams(mass=-5.0), "car.", widen={"mass": (-10.0, 5000.0)})


def test_units_and_reference():
    p = PlantParams.per22()
    assert schema.unit_of(p, "mass") == "kg" and schema.unit_of(p, "mu_road[2]") == "-"
    assert schema.unit_of(p, "steering.slope") == "in/deg"
    assert schema.unit_of(p, "no_such_thing") is None
    ref = schema.reference_markdown({"car": p, "driver": DriverParams.default()})
    for leaf in schema.leaf_specs(p):
        assert f"`car.{leaf.name}`" in ref
    assert "| `driver.kp` | 1/(m/s) | [0, inf) | [0, 20] | 0.4 |" in ref


def test_controller_beliefs_share_the_cars_names():
    """One name per physical quantity (issue 9): every controller leaf that believes a plant
    quantity has the plant's name and the same unit."""
    plant, ctl = PlantParams.per22(), ControllerParams.per22()
    shared = {"izz", "gear", "t_max", "p_max", "h_cg", "mass", "r_eff", "eta_m", "cla",
              "rho_air", "roll_split_front", "tau_motor", "brake_coef"}
    for name in shared:
        assert schema.unit_of(ctl, name) == schema.unit_of(plant, name), name
