"""Ground-truth occlusion and flow from the simulator on hand-built poses."""

import numpy as np
import pytest
import torch

import perceptcore
from perceptcore.data import open as open_dataset
from perceptcore.data.scenes import Renderer, make_scene, renderer_for
from perceptcore.data.visibility import carry, occlusion_truth, true_flow
from perceptcore.occlusion import round_trip_errors

ARM_LEFT = np.array([-0.8, 0.5, 0.0, -0.8])  # the arm reaches left of the box, in full view
BEHIND_BOX = np.array([0.6, 0.5, 0.0, -0.8])  # swung right: the lower arm goes behind the box


@pytest.fixture(scope="module")
def renderers():
    made = {occluder: Renderer(make_scene("arm4", occluder=occluder), 64) for occluder in (False, True)}
    yield made
    for r in made.values():
        r.close()


def test_back_projected_pixels_lie_on_their_links(renderers):
    r = renderers[True]
    body, link, depth = r.surface(ARM_LEFT)
    v, u = np.nonzero(np.isin(body, r.robots))
    rays = np.linalg.inv(r.intrinsics()) @ np.stack([u, v, np.ones_like(u)])
    world = (np.linalg.inv(r.extrinsics()) @ np.vstack([rays * depth[v, u], np.ones(len(u))]))[:3].T
    for (b, li), point in zip(zip(body[v, u], link[v, u]), world):
        low, high = (np.array(c) for c in r.p.getAABB(int(b), int(li)))
        assert np.all(point > low - 0.02) and np.all(point < high + 0.02)


def test_nothing_is_occluded_without_a_move(renderers):
    robot, occluded = occlusion_truth(renderers[True], ARM_LEFT, ARM_LEFT)
    assert robot.sum() > 200 and not occluded.any()


def test_the_box_hides_the_arm_that_moves_behind_it(renderers):
    robot, with_box = occlusion_truth(renderers[True], ARM_LEFT, BEHIND_BOX)
    robot_free, without_box = occlusion_truth(renderers[False], ARM_LEFT, BEHIND_BOX)
    assert not (robot & ~robot_free).any(), "the box can only hide robot pixels"
    assert not (without_box & robot & ~with_box).any(), "what another link hides stays hidden with the box"
    assert with_box.sum() - (without_box & robot).sum() > 50
    assert with_box.sum() < robot.sum(), "part of the arm stays in view"


def test_true_flows_come_back_where_the_arm_stays_in_view(renderers):
    r = renderers[True]
    robot, occluded, flow = carry(r, ARM_LEFT, ARM_LEFT)
    assert np.abs(flow).max() < 1e-9 and not occluded.any()
    nudged = ARM_LEFT + np.array([0.1, 0.05, 0.05, 0.05])
    robot, occluded, f12 = carry(r, ARM_LEFT, nudged)
    assert np.array_equal(true_flow(r, ARM_LEFT, nudged), f12)
    assert np.abs(f12[:, ~robot]).max() == 0 and np.abs(f12[:, robot]).max() > 0.3, "only the robot moves"
    error = round_trip_errors(torch.from_numpy(f12), torch.from_numpy(true_flow(r, nudged, ARM_LEFT)), (0,))[0].numpy()
    assert np.percentile(error[robot & ~occluded], 90) < 0.25
    robot, occluded, f12 = carry(r, ARM_LEFT, BEHIND_BOX)
    error = round_trip_errors(torch.from_numpy(f12), torch.from_numpy(true_flow(r, BEHIND_BOX, ARM_LEFT)), (0,))[
        0
    ].numpy()
    assert np.median(error[occluded]) > 3 * np.median(error[robot & ~occluded]), "what the box hides does not come back"


def test_the_exact_flow_warps_a_reference_onto_the_target(renderers):
    r = renderers[False]
    moved = ARM_LEFT + np.array([0.2, 0.1, 0.1, 0.1])  # robot pixels move about a pixel
    target, reference = (
        torch.from_numpy(r.render(x)[0]).permute(2, 0, 1).float()[None] / 255 for x in (ARM_LEFT, moved)
    )
    robot, _, flow = carry(r, ARM_LEFT, moved)  # on the target's grid, pointing into the reference
    on_robot = torch.from_numpy(robot)

    def error(image):
        return (image - target)[0][:, on_robot].pow(2).mean()

    assert error(perceptcore.warp(reference, torch.from_numpy(flow)[None])) < 0.3 * error(reference)
    assert error(perceptcore.warp(reference, -torch.from_numpy(flow)[None])) > error(reference), (
        "the other way is worse"
    )


def test_a_store_names_the_simulator_that_rendered_it(arm4_uniform):
    store = open_dataset(arm4_uniform)
    renderer = renderer_for(store.attrs)
    try:
        state = store.states[0].double().numpy()
        assert np.array_equal(renderer.render(state)[0], store.images([0])[0].numpy())
    finally:
        renderer.close()
    larger = renderer_for(store.attrs, 48)
    assert larger.size == 48 and larger.render(state)[0].shape == (48, 48, 3)
    larger.close()
    assert renderer_for({"source": {"generator": "perceptcore data import-video"}}) is None
