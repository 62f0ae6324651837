import numpy as np
import pytest

from geo6dpose.errors import ConfigError
from geo6dpose.onboarding.views import fibonacci_sphere, num_directions, num_inplane, num_views, view_rotations

PAPER_COUNTS = {(25, 60): 396, (15, 45): 1464, (20, 60): 618, (30, 60): 270, (30, 45): 360, (45, 60): 120}


@pytest.mark.parametrize("alpha,delta", sorted(PAPER_COUNTS))
def test_paper_template_counts(alpha, delta):
    R = view_rotations(alpha, delta)
    assert len(R) == num_views(alpha, delta) == PAPER_COUNTS[(alpha, delta)]


def test_rotations_are_proper():
    R = view_rotations(25, 60)
    assert np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)


def test_fibonacci_spacing_matches_alpha():
    # nearest-neighbour angle of the lattice is close to alpha: the sampling is as dense as stated
    for alpha in (15, 25, 45):
        d = fibonacci_sphere(num_directions(alpha))
        cos = np.clip(d @ d.T, -1, 1) - 2 * np.eye(len(d))
        nn = np.degrees(np.arccos(cos.max(1)))
        assert 0.7 * alpha < np.median(nn) < 1.2 * alpha


def test_camera_looks_at_object():
    # object origin projects to the optical axis for every view: R v_cam = -(0,0,1)*|.| of direction
    R = view_rotations(30, 60)
    d = np.repeat(fibonacci_sphere(num_directions(30)), 6, axis=0)
    cam_pos_in_cam = np.einsum("nij,nj->ni", R, d)
    assert np.allclose(cam_pos_in_cam, [0, 0, -1], atol=1e-9)


def test_bad_delta():
    with pytest.raises(ConfigError):
        view_rotations(25, 70)


@pytest.mark.parametrize("delta", [float("nan"), float("inf"), -float("inf"), 0.0, -60.0, 3.6e11, 361.0, 720.0,
                                   np.float64("nan"), True, "60"])
def test_invalid_inplane_step_raises_config_error(delta):
    """NaN, inf, <= 0, non-numbers and steps giving 0 rotations (3.6e11: 360 / delta ~ 1e-9, which
    used to round to 0 in-plane rotations) are refused, never turned into 0 views."""
    with pytest.raises(ConfigError, match="delta_deg"):
        num_inplane(delta)
    with pytest.raises(ConfigError, match="delta_deg"):
        view_rotations(25, delta)


@pytest.mark.parametrize("alpha", [float("nan"), float("inf"), 0.0, -25.0, 181.0, 1e-200, True, "25"])
def test_invalid_sphere_spacing_raises_config_error(alpha):
    with pytest.raises(ConfigError, match="alpha_deg"):
        num_directions(alpha)
    with pytest.raises(ConfigError, match="alpha_deg"):
        num_views(alpha, 60)


def test_valid_steps_at_the_edges_of_the_range():
    assert num_inplane(360) == 1 and num_inplane(360.0) == 1 and num_inplane(np.float32(60)) == 6
    assert num_inplane(1e-3) == 360_000  # divides 360 to 1e-9
    assert num_directions(180) == 1 and num_directions(np.int64(25)) == 66
