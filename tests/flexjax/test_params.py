"""Parameters: PZT constants, patch matrices (MODEL.md §5) and validation."""

import re

import numpy as np
import pytest

from flexjax import Geometry, LinkParams, ModalParams, PatchParams, PlantParams, preset
from flexjax.modes import exact_roots, shape
from tests.flexjax._reference import mode_shape, patch_matrix_reference

EPSILON_0 = 8.8541878128e-12


def test_pzt_constants_match_model_md():
    """λ_a = −1.3068e−4 N·m/V, C_p = 7.526e−9 F, λ_s = −1.7364e4 V/rad (MODEL.md §5)."""
    patches = PatchParams()
    np.testing.assert_allclose(patches.actuator_constant, -1.3068e-4, rtol=1e-4)
    np.testing.assert_allclose(patches.sensor_capacitance, 7.526e-9, rtol=1e-4)
    np.testing.assert_allclose(patches.sensor_constant, -1.7364e4, rtol=1e-4)


def test_pzt_constants_follow_their_formulas():
    """λ_a = E_p d31 b (t_b+t_p)/2, C_p = 1700 ε0 b l_s/t_p, λ_s = b E_p d31 t_eq / C_p,
    evaluated by hand from the MODEL.md inputs."""
    e_p, d31, b, t_b, t_p, l_s = 6.6e10, -180e-12, 0.010, 0.002, 0.0002, 0.010
    t_eq = (t_b + t_p) / 2
    c_p = 1700 * EPSILON_0 * b * l_s / t_p
    patches = PatchParams()
    np.testing.assert_allclose(patches.actuator_constant, e_p * d31 * b * t_eq, rtol=1e-14)
    np.testing.assert_allclose(patches.sensor_capacitance, c_p, rtol=1e-14)
    np.testing.assert_allclose(patches.sensor_constant, b * e_p * d31 * t_eq / c_p, rtol=1e-14)


def test_model_constants_carry_pzt_constants(constants):
    """ModelConstants holds λ_s and λ_a per link, both negative (MODEL.md §5)."""
    np.testing.assert_allclose(constants.actuator_constant, [-1.3068e-4] * 3, rtol=1e-4)
    np.testing.assert_allclose(constants.sensor_constant, [-1.7364e4] * 3, rtol=1e-4)


def test_patch_matrices_are_slope_differences(constants):
    """A_s, A_a = Y_j'(x_k + l/2) − Y_j'(x_k − l/2) from the analytic slope (10 mm, 30 mm)."""
    theta = exact_roots(5)
    link = LinkParams()
    centers = (0.05, 0.10, 0.15)
    a_s = patch_matrix_reference(theta, centers, 0.010, link.mass, link.length)
    a_a = patch_matrix_reference(theta, centers, 0.030, link.mass, link.length)
    for i in range(3):
        np.testing.assert_allclose(constants.sensor_matrix[i], a_s, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(constants.actuator_matrix[i], a_a, rtol=1e-12, atol=1e-12)
    assert not np.allclose(a_s, a_a)
    assert (
        np.abs(np.asarray(constants.sensor_matrix - constants.actuator_matrix)).max()
        > 0.1 * np.abs(a_a).max()
    )


def test_patch_matrix_from_finite_difference_of_shape(constants):
    """The slope difference equals a central finite difference of Y itself (no Y' used)."""
    theta = exact_roots(5)
    link = LinkParams()
    h = 1e-7

    def slope(x):
        return (shape(theta, x + h, link) - shape(theta, x - h, link)) / (2 * h)

    centers = np.array([0.05, 0.10, 0.15])
    for length, matrix in ((0.010, constants.sensor_matrix), (0.030, constants.actuator_matrix)):
        fd = slope(centers + length / 2) - slope(centers - length / 2)
        np.testing.assert_allclose(matrix[0], fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_patch_shapes_and_probe_are_mode_values(constants):
    """patch_shapes = Y_j(x_k) and probe_shapes = Y_j(3L/4)."""
    theta = exact_roots(5)
    np.testing.assert_allclose(
        constants.patch_shapes[2], mode_shape(theta, [0.05, 0.1, 0.15], 0.011, 0.2), rtol=1e-12
    )
    np.testing.assert_allclose(
        constants.probe_shapes[1], mode_shape(theta, [0.15], 0.011, 0.2)[0], rtol=1e-12
    )


# ---------------------------------------------------------------------- validation


def _raises_naming(value_text: str):
    return pytest.raises(ValueError, match=re.escape(value_text))


@pytest.mark.parametrize(
    "make, text",
    [
        (lambda: LinkParams(length=-0.2), "-0.2"),
        (lambda: LinkParams(mass=-0.011), "-0.011"),
        (lambda: Geometry(link_length=-0.2), "-0.2"),
        (lambda: Geometry(stroke=0.0), "0.0"),
        (lambda: PatchParams(sensor_length=-0.01), "-0.01"),
        (lambda: PlantParams(dt=-1e-4), "-0.0001"),
    ],
)
def test_negative_sizes_raise_naming_the_value(make, text):
    """A negative or zero size raises ValueError whose message contains the bad value."""
    with _raises_naming(text):
        make()


def test_patch_outside_link_raises():
    """An actuator centred at 5 mm spans [−10, 20] mm: outside [0, L]; the message names it."""
    with _raises_naming("0.005"):
        PlantParams(patches=PatchParams(centers=(0.005, 0.10, 0.15)))
    with _raises_naming("0.195"):
        PlantParams(patches=PatchParams(centers=(0.05, 0.10, 0.195)))


def test_overlapping_actuators_raise():
    """Actuators (30 mm) at 50 and 70 mm overlap on their face: [35, 65] and [55, 85] mm."""
    with pytest.raises(ValueError, match="overlap") as info:
        PlantParams(patches=PatchParams(centers=(0.05, 0.07, 0.15)))
    assert "0.065" in str(info.value) and "0.055" in str(info.value)


def test_overlapping_sensors_raise():
    """Sensors of 60 mm at 50 and 100 mm overlap ([20, 80] and [70, 130] mm), actuators don't."""
    with pytest.raises(ValueError, match="sensor") as info:
        PlantParams(patches=PatchParams(sensor_length=0.060))
    assert "overlap" in str(info.value) and "0.08" in str(info.value) and "0.07" in str(info.value)


def test_sensor_over_actuator_is_accepted():
    """Sensor and actuator of a pair share a centre on opposite faces: allowed (the default),
    also when the sensor is as long as the actuator."""
    plant = PlantParams()
    plant.patches.check_on_link(plant.link.length)
    PlantParams(patches=PatchParams(sensor_length=0.030, actuator_length=0.030))


def test_r_sim_zero_raises():
    """r_sim = 0 is rejected and named."""
    with pytest.raises(ValueError, match="r_sim") as info:
        ModalParams(r_sim=0, r_ctrl=0)
    assert "0" in str(info.value)


def test_r_ctrl_above_r_sim_raises():
    """More controlled modes than simulated ones is rejected, naming both counts."""
    with pytest.raises(ValueError, match="r_ctrl=4") as info:
        ModalParams(r_sim=3, r_ctrl=4)
    assert "r_sim=3" in str(info.value)


@pytest.mark.parametrize("period", [1.5e-4, 0.5e-4, 2.0001e-4])
def test_control_period_not_multiple_of_dt_raises(period):
    """control_period must be a whole multiple (≥ 1) of dt; the message names the period."""
    with _raises_naming(repr(period)):
        PlantParams(dt=1e-4, control_period=period)


def test_control_period_multiple_gives_substeps():
    """A period of 3 dt is accepted and gives 3 plant steps per control sample."""
    assert PlantParams(dt=1e-4, control_period=3e-4).substeps == 3
    assert PlantParams().substeps == 1


def test_unknown_preset_raises_and_presets_build():
    """Presets exist under the MODEL.md names; an unknown one is named in the error."""
    assert preset("paper-experiment").modal.r_ctrl == 2
    assert preset("physical").modal.frequencies == "physical"
    with _raises_naming("'nope'"):
        preset("nope")


def test_link_length_must_match_geometry():
    """LinkParams.length and Geometry.link_length describe the same link: a mismatch raises,
    naming both values."""
    with pytest.raises(ValueError, match=re.escape("0.3")) as info:
        PlantParams(link=LinkParams(length=0.3))
    assert "0.2" in str(info.value)
