"""geometry: angle wrapping and directions against analytic answers."""

import numpy as np

from brainslam_ti.geometry import angle_error, direction_of, phase_angle, wrap_angle


def test_both_wrappings_land_in_minus_pi_to_pi_and_keep_the_angle_modulo_a_turn():
    a = np.linspace(-20.0, 20.0, 4001)
    for wrapped in (wrap_angle(a), phase_angle(a)):
        assert np.all(np.abs(wrapped) <= np.pi + 1e-12)
        turns = (a - wrapped) / (2 * np.pi)
        np.testing.assert_allclose(turns, np.round(turns), atol=1e-12)
    np.testing.assert_allclose(wrap_angle(a), phase_angle(a), atol=1e-12)
    assert isinstance(wrap_angle(7.0), float) and abs(wrap_angle(7.0) - (7.0 - 2 * np.pi)) < 1e-15


def test_angle_error_and_direction_of():
    np.testing.assert_allclose(angle_error([0.1, 3.0, -3.0], [6.2, -3.0, 3.0]), [0.1 + 2 * np.pi - 6.2, 2 * np.pi - 6.0, 2 * np.pi - 6.0])
    np.testing.assert_allclose(direction_of(np.array([1.0, 0.0, -1.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0, -1.0, -1.0])),
                               [0.0, np.pi / 2, np.pi, 3 * np.pi / 2, 7 * np.pi / 4])
