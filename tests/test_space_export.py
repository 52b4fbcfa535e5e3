"""The field's coordinates back to the world (Space.world_to_field / field_to_world) and meshes exported from
ndc and contract runs (export.map_mesh): points round-trip, an analytic sphere marched in NDC or contracted
space comes back round in world units with outward normals and faces wound as before, and `gridnerf export`
on a contract run writes world coordinates."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from helpers import gridnerf
from test_spaces import moved_capture  # the same capture in another world frame
from gridnerf.config import Config
from gridnerf.contraction import Contraction
from gridnerf.export import DensityGrid, map_mesh, marching_cubes, read_ply
from gridnerf.scenes.unbounded import make_forward_scene
from gridnerf.spaces import ContractSpace, space_from_config

pytestmark = pytest.mark.usefixtures("one_torch_thread", "one_cli_thread")


def random_rotation(seed: int) -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64))
    return q * torch.sign(torch.linalg.det(q))


@pytest.fixture(scope="module")
def ndc_space():
    """The NDC space of make_forward_scene's cameras moved into a rotated, shifted world frame."""
    scene = moved_capture(make_forward_scene(), random_rotation(5), torch.tensor([1.5, -3.0, 2.0], dtype=torch.float64))
    cfg = Config()
    cfg.scene.space = "ndc"
    return space_from_config(cfg, scene, torch.device("cpu"))


@pytest.fixture(scope="module")
def contract_space():
    return ContractSpace(torch.tensor([0.3, -0.2, 0.5]), 2.5, Contraction(2.0, 0.05, 1000.0))


def in_front(space, n, gen):
    """World points 3 to 20 units ahead of the NDC space's cameras, inside their view."""
    z = -torch.empty(n, dtype=torch.float64).uniform_(3.0, 20.0, generator=gen)
    xy = (torch.rand(n, 2, generator=gen, dtype=torch.float64) - 0.5) * 0.6 * -z[:, None]
    p = torch.cat([xy, z[:, None]], 1)
    return p @ space.rotation.T + space.origin


def test_points_round_trip(ndc_space, contract_space):
    gen = torch.Generator().manual_seed(0)
    p = in_front(ndc_space, 500, gen)
    x = ndc_space.world_to_field(p)
    assert (x.abs() < 1.0).all()  # inside the cameras' frusta: within NDC's [-1, 1]^3
    torch.testing.assert_close(ndc_space.field_to_world(x), p, rtol=1e-9, atol=1e-9)
    scale = torch.logspace(-1, 2, 500, dtype=torch.float64)[:, None]
    q = torch.randn(500, 3, generator=gen, dtype=torch.float64) * scale
    y = contract_space.world_to_field(q)
    assert (y.abs().amax(-1) < 2.0).all()
    torch.testing.assert_close(contract_space.field_to_world(y), q, rtol=1e-9, atol=1e-9)


def sphere_mesh(space, centre, radius, lo, hi, n=48):
    """Marching cubes of a world sphere's density (1 inside, 0 outside, smooth) sampled on an n^3 lattice of
    the space's field coordinates spanning [lo, hi]."""
    axes = [torch.linspace(float(lo[i]), float(hi[i]), n, dtype=torch.float64) for i in range(3)]
    x = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    dist = (space.field_to_world(x) - centre).norm(dim=-1)
    density = torch.sigmoid((radius - dist) / (0.2 * radius)).reshape(n, n, n).numpy().astype(np.float32)
    grid = DensityGrid(density, lo.numpy().astype(np.float64),
                       ((hi - lo) / (n - 1)).numpy().astype(np.float64))
    return marching_cubes(grid, 0.5)


def winding(mesh) -> np.ndarray:
    """Per face: the sign of its (b - a) x (c - a) normal against its vertices' mean normal."""
    v = mesh.vertices.astype(np.float64)
    a, b, c = (v[mesh.faces[:, k]] for k in range(3))
    return np.sign(np.einsum("ij,ij->i", np.cross(b - a, c - a), mesh.normals[mesh.faces].mean(1)))


@pytest.mark.parametrize("which", ["ndc", "contract"])
def test_a_sphere_marched_in_field_coordinates_comes_back_round(which, ndc_space, contract_space):
    """A world sphere marched in the field's coordinates: mapped back, its vertices lie on the sphere (to
    the lattice's resolution), its normals point outward (towards lower density) and its faces keep the
    winding marching cubes gave them against the normals (NDC turns orientation over: map_mesh rewinds)."""
    space = ndc_space if which == "ndc" else contract_space
    if which == "ndc":
        centre, radius = in_front(space, 1, torch.Generator().manual_seed(1))[0], 1.5
        centre = space.origin + (centre - space.origin) * (8.0 / float((centre - space.origin).norm()))
    else:
        centre, radius = torch.tensor([3.0, 1.0, -2.0], dtype=torch.float64), 2.0  # straddles the unit cube
        centre = centre + space.center.double()
    # the sphere's box in field coordinates: its world bounding box's corners and face centres, mapped
    signs = torch.tensor([[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], dtype=torch.float64)
    pts = centre + radius * 1.3 * signs
    f = space.world_to_field(pts)
    lo, hi = f.amin(0), f.amax(0)
    field_mesh = sphere_mesh(space, centre, radius, lo, hi)
    before = winding(field_mesh)
    mesh = map_mesh(field_mesh, space.field_to_world)
    v = torch.from_numpy(mesh.vertices).double()
    r = (v - centre).norm(dim=-1)
    assert float((r - radius).abs().max()) < 0.1 * radius, (float(r.min()), float(r.max()))
    outward = ((v - centre) / r[:, None] * torch.from_numpy(mesh.normals).double()).sum(-1)
    low = (float(outward.min()), float(outward.quantile(0.01)))
    assert low[0] > 0.0 and low[1] > 0.9, low
    if which == "ndc":  # the field's normals were not outward in the world: the map bent them
        assert float(np.einsum("ij,ij->i", field_mesh.normals, (v - centre).numpy()).min()) < 0
    np.testing.assert_array_equal(winding(mesh), before)
    assert len(mesh.vertices) == len(field_mesh.vertices) and mesh.colors is field_mesh.colors


def test_export_of_a_contract_run_writes_world_coordinates(tmp_path):
    """`gridnerf export --mesh` on a short contract run writes the mesh marched in the field's coordinates
    moved to the world (map_mesh through field_to_world), not the field's coordinates themselves."""
    from gridnerf import export as ex
    from gridnerf.cli.runs import load_run
    from gridnerf.rundir import RunDir

    run = tmp_path / "run"
    rc, _, err = gridnerf("train", "--config", "tiny", "--set", "scene.space=contract", "--steps", "40",
                          "--no-progress", "--no-eval", "--out", run)
    assert rc == 0, err
    rc, out, err = gridnerf("export", run, "--mesh", tmp_path / "m.ply", "--grid", tmp_path / "g.vti",
                            "--level", "0.15")
    assert rc == 0, err
    assert "the field's contract coordinates" in out
    written = read_ply(tmp_path / "m.ply")
    trainer = load_run(RunDir(run), "cpu", training_views=False)
    lattice = ex.sample_density(trainer.field, *ex.default_lattice(trainer.field, trainer.aabb))
    field_mesh = ex.marching_cubes(lattice, 0.15)
    assert len(written.vertices) == len(field_mesh.vertices) > 0
    world = map_mesh(field_mesh, trainer.space.field_to_world)
    np.testing.assert_allclose(written.vertices, world.vertices, rtol=1e-5, atol=1e-5)
    gap = np.abs(written.vertices - field_mesh.vertices).max()
    assert gap > 0.1 * trainer.space.radius, gap  # the world is not the field's [-2, 2]^3


def test_marching_cubes_normals_follow_a_non_cubic_lattice():
    """A sphere sampled with 10x finer spacing along z than x, y: the normals are the density's descent per
    unit length (radial), not per lattice index (skimage's own, tilted towards z)."""
    n, spacing = 40, np.array([0.1, 0.1, 0.01])
    axes = [np.arange(n) * s for s in spacing]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    centre = np.array([2.0, 2.0, 0.2])
    dist = np.linalg.norm((x - centre) * [1.0, 1.0, 10.0], axis=-1)  # a sphere of radius 1 in lattice units
    density = (1.0 / (1.0 + np.exp((dist - 1.0) / 0.2))).astype(np.float32)
    mesh = marching_cubes(DensityGrid(density, np.zeros(3), spacing), 0.5)
    radial = (mesh.vertices - centre) * [1.0, 1.0, 100.0]  # the ellipsoid's outward gradient direction
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    assert float(np.einsum("ij,ij->i", mesh.normals, radial).min()) > 0.95
