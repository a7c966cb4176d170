"""Scene edits on a LIBERO (robosuite) model for the LIBERO-Plus axes, on the compiled MuJoCo model and data.

Every LIBERO arena has walls (geoms `wall_*`, material `walls_mat`) and a floor (`floor`, `floorplane`);
most scenes add a table (`table_visual`, `table_texture`), the study scenes a desk, the kitchen scenes a backdrop;
LIBERO-Object's objects stand on the floor. The env restores the model arrays the edits touch (`MUTABLE`) on every reset.
"""

from __future__ import annotations

import mujoco
import numpy as np

from worldpilot.sim.tabletop.render import CameraPose

AGENT_CAMERA, WRIST_CAMERA = "agentview", "robot0_eye_in_hand"
MUTABLE = ("light_dir", "light_pos", "light_diffuse", "light_ambient", "light_specular", "geom_matid", "geom_rgba",
           "mat_rgba")
# arena materials the background axis swaps onto the surface / the room (every LIBERO scene has them)
ARENA_MATERIALS = ("floorplane", "table_texture", "walls_mat", "table_mat", "table_legs")
COLLISION_GROUP = 0  # robosuite's collision geoms; its renderer hides them (and so does ours)
ARM_GROUP = 5  # the Panda's links up to the wrist, never seen by the wrist camera (skipped there)
ARM_BODIES = tuple(f"robot0_link{i}" for i in range(7)) + ("mount0_base",)


def _geom_name(model: mujoco.MjModel, g: int) -> str:
    return model.geom(g).name or ""


def surface_geoms(model: mujoco.MjModel, data: mujoco.MjData, objects: list[tuple[str, int]]) -> np.ndarray:
    """The scene geoms the movable objects stand on (a table top, a desk, LIBERO-Object's floor): what a ray cast
    straight down from each object hits first among the visible geoms, other objects and fixtures not counted;
    the floor when no ray hits anything else."""
    hits, geom_id = set(), np.zeros(1, np.int32)
    visible = np.array([0, 1, 0, 0, 0, 0], np.uint8)
    movable = {object_root(model, n) for n, _ in objects}
    for name, adr in objects:
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{name}_main")
        if mujoco.mj_ray(model, data, data.qpos[adr:adr + 3].copy(), np.array([0.0, 0.0, -1.0]), visible, 1, body,
                         geom_id) >= 0 and model.body_rootid[model.geom_bodyid[geom_id[0]]] not in movable:
            root = model.body(model.body_rootid[model.geom_bodyid[geom_id[0]]]).name
            if root == "world" or not root.endswith("_main"):  # the arena's, not a fixture's (`<fixture>_main`)
                hits.add(int(geom_id[0]))
    return np.array(sorted(hits) or [g for g in range(model.ngeom) if _geom_name(model, g) == "floor"], int)


def room_geoms(model: mujoco.MjModel, surface: np.ndarray) -> np.ndarray:
    """The arena's other visible geoms (walls, floor, a kitchen's or study's backdrop): the world body's."""
    keep = set(surface.tolist())
    return np.array([g for g in range(model.ngeom) if model.geom_bodyid[g] == 0 and g not in keep
                     and model.geom_group[g] != COLLISION_GROUP], int)


def material_id(model: mujoco.MjModel, name: str) -> int:
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, name)
    if i < 0:
        raise KeyError(f"material: {name!r} not in this LIBERO model")
    return i


def set_background(model: mujoco.MjModel, geoms: tuple[np.ndarray, np.ndarray], surface_mat: str | None,
                   surface_tint, room_mat: str | None, room_tint) -> None:
    """Swap the material of the surface's / the room's geoms (`geoms`: their ids; None keeps it) and tint it
    (material rgba multiplies the texture)."""
    for geoms, mat, tint in ((geoms[0], surface_mat, surface_tint), (geoms[1], room_mat, room_tint)):
        if len(geoms) == 0:
            continue
        if mat is not None:
            model.geom_matid[geoms] = material_id(model, mat)
        if tint is not None:
            for m in set(model.geom_matid[geoms].tolist()):
                model.mat_rgba[m, :3] = np.clip(model.mat_rgba[m, :3] * np.asarray(tint), 0, 1)


def agentview_pose(model: mujoco.MjModel, data: mujoco.MjData, pivot_near: np.ndarray) -> CameraPose:
    """LIBERO's agentview camera as a free orbit camera (same fovy, no roll): the pivot is the point on its view ray
    closest to `pivot_near` (the objects' centroid), so the camera axis orbits about the middle of the scene."""
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, AGENT_CAMERA)
    pos = np.array(data.cam_xpos[cam])
    fwd = -np.array(data.cam_xmat[cam]).reshape(3, 3)[:, 2]  # a camera looks along its -z
    dist = float(np.dot(np.asarray(pivot_near) - pos, fwd))
    azimuth = float(np.degrees(np.arctan2(fwd[1], fwd[0])))
    elevation = float(np.degrees(np.arcsin(np.clip(fwd[2], -1, 1))))
    return CameraPose(tuple(float(v) for v in pos + dist * fwd), dist, azimuth, elevation)


def decimate_meshes(model: mujoco.MjModel, cell: float, min_faces: int = 200) -> tuple[int, int]:
    """Simplify the drawn-only meshes in place by vertex clustering, before a renderer uploads them: the vertices of
    each `cell`-metre grid cell merge into one of them, and the faces that collapse or repeat are dropped (the kept
    faces keep their normals and texture coordinates). Meshes of colliding geoms and those under `min_faces` faces
    are left as they are, so contacts do not change. Returns the mesh faces (before, after)."""
    mesh = mujoco.mjtGeom.mjGEOM_MESH
    colliding = {int(model.geom_dataid[g]) for g in range(model.ngeom)
                 if model.geom_type[g] == mesh and (model.geom_contype[g] or model.geom_conaffinity[g])}
    before = int(model.mesh_facenum.sum())
    if cell <= 0:
        return before, before
    for i in range(model.nmesh):
        nf, fa = int(model.mesh_facenum[i]), int(model.mesh_faceadr[i])
        if i in colliding or nf < min_faces:
            continue
        va, nv = int(model.mesh_vertadr[i]), int(model.mesh_vertnum[i])
        cells = np.floor(model.mesh_vert[va:va + nv] / cell).astype(np.int64)
        _, first, inverse = np.unique(cells, axis=0, return_index=True, return_inverse=True)
        faces = first[inverse.reshape(-1)][model.mesh_face[fa:fa + nf]]
        keep = np.flatnonzero((faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2])
                              & (faces[:, 0] != faces[:, 2]))
        _, unique = np.unique(np.sort(faces[keep], axis=1), axis=0, return_index=True)
        keep = np.sort(keep[unique])
        k = len(keep)
        model.mesh_face[fa:fa + k] = faces[keep]
        model.mesh_facenormal[fa:fa + k] = model.mesh_facenormal[fa + keep]
        model.mesh_facetexcoord[fa:fa + k] = model.mesh_facetexcoord[fa + keep]
        model.mesh_facenum[i] = k
    return before, int(model.mesh_facenum.sum())


def group_arm_links(model: mujoco.MjModel) -> np.ndarray:
    """Move the visual geoms of ARM_BODIES into ARM_GROUP (drawing only; contacts go by contype / conaffinity)."""
    bodies = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in ARM_BODIES]
    geoms = np.flatnonzero(np.isin(model.geom_bodyid, [b for b in bodies if b >= 0]) & (model.geom_group == 1))
    model.geom_group[geoms] = ARM_GROUP
    return geoms


def free_joints(model: mujoco.MjModel, names) -> list[tuple[str, int]]:
    """(object name, qpos address) of the free joint of each movable object in `names` that has one."""
    out = []
    for n in names:
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{n}_joint0")
        if j >= 0 and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            out.append((n, int(model.jnt_qposadr[j])))
    return out


def robot_contacts(model: mujoco.MjModel, data: mujoco.MjData) -> int:
    """Contacts between a robot / gripper geom and anything that is not the robot (after mj_forward)."""
    n = int(data.ncon)
    if n == 0:
        return 0
    names = np.array([model.body(b).name.startswith(("robot0_", "gripper0_", "mount0_")) for b in range(model.nbody)])
    robot = names[model.geom_bodyid]
    return int(np.sum(robot[data.contact.geom1[:n]] != robot[data.contact.geom2[:n]]))


def offset_joints(model: mujoco.MjModel, data: mujoco.MjData, qpos_idx: np.ndarray, rng: np.random.Generator,
                  band: tuple[float, float], tries: int = 30) -> np.ndarray:
    """Move the arm's joints by a random joint-space direction with norm in `band` (rad), inside the joint limits;
    redrawn while the arm would touch the scene. -> the offset applied."""
    start = np.array(data.qpos[qpos_idx])
    jnt = [int(np.flatnonzero(model.jnt_qposadr == a)[0]) for a in qpos_idx]
    low, high = model.jnt_range[jnt, 0], model.jnt_range[jnt, 1]
    best, best_hits = np.zeros(len(start)), None
    for _ in range(tries):
        d = rng.normal(size=len(start))
        offset = d / np.linalg.norm(d) * rng.uniform(*band)
        data.qpos[qpos_idx] = np.clip(start + offset, low + 1e-3, high - 1e-3)
        data.qvel[:] = 0.0
        mujoco.mj_forward(model, data)
        hits = robot_contacts(model, data)
        if best_hits is None or hits < best_hits:
            best, best_hits = data.qpos[qpos_idx] - start, hits
        if hits == 0:
            break
    data.qpos[qpos_idx] = start + best
    return best


def displace_objects(data: mujoco.MjData, objects: list[tuple[str, int]], radius: dict[str, float],
                     rng: np.random.Generator, max_shift: float, tries: int = 100) -> np.ndarray:
    """Move every movable object in the table plane by up to `max_shift` m (at least half of it), so that no two
    objects come closer than their radii allow (or than they already were). -> the (n, 2) shifts applied."""
    if not objects:
        return np.zeros((0, 2))
    adr = np.array([a for _, a in objects])
    xy0 = np.stack([data.qpos[a:a + 2] for a in adr])
    r = np.array([radius[n] for n, _ in objects])
    need = np.minimum(np.linalg.norm(xy0[:, None] - xy0[None], axis=-1), r[:, None] + r[None] + 0.01)
    np.fill_diagonal(need, 0.0)
    shift = np.zeros_like(xy0)
    for _ in range(tries):
        d = rng.normal(size=xy0.shape)
        cand = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.5, 1.0, (len(adr), 1)) * max_shift
        xy = xy0 + cand
        if np.all(np.linalg.norm(xy[:, None] - xy[None], axis=-1) >= need - 1e-9):
            shift = cand
            break
    for a, s in zip(adr, shift):
        data.qpos[a:a + 2] += s
    data.qvel[:] = 0.0
    return shift


def _bottom_offset(model: mujoco.MjModel, data: mujoco.MjData, root: int, z: float) -> float:
    """How far below its body origin height `z` a movable object's geoms reach (their bounding boxes; after
    mj_forward)."""
    geoms = np.flatnonzero(model.body_rootid[model.geom_bodyid] == root)
    low = np.inf
    for g in geoms:
        rz = np.asarray(data.geom_xmat[g]).reshape(3, 3)[2]
        centre, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
        low = min(low, float(data.geom_xpos[g][2] + rz @ centre - np.abs(rz) @ half))
    return z - low if np.isfinite(low) else 0.0


_SIGNS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)


def object_root(model: mujoco.MjModel, name: str) -> int:
    """The root body of a LIBERO object instance (`<name>_main`'s tree: the body its free joint moves)."""
    return int(model.body_rootid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{name}_main")])


def box_corners(model: mujoco.MjModel, data: mujoco.MjData, geoms) -> np.ndarray:
    """(8 per geom, 3): the world corners of `geoms`' bounding boxes, as they stand (after mj_forward)."""
    return np.concatenate([(model.geom_aabb[g, :3] + _SIGNS * model.geom_aabb[g, 3:]) @ data.geom_xmat[g].reshape(3, 3).T
                           + data.geom_xpos[g] for g in geoms]) if len(geoms) else np.zeros((0, 3))


def footprint_radius(model: mujoco.MjModel, data: mujoco.MjData, root: int) -> float:
    """How far a movable object reaches in the table plane from its body origin: the farthest corner of its collision
    geoms' bounding boxes (after mj_forward, as it stands). robosuite's `horizontal_radius` is no such bound for
    every LIBERO object (the basket's is 2.5 cm across a 14 cm basket, the yellow mug's 0.5 cm), so the layout axis
    reads this instead."""
    geoms = np.flatnonzero((model.body_rootid[model.geom_bodyid] == root)
                           & ((model.geom_contype != 0) | (model.geom_conaffinity != 0)))
    pts = box_corners(model, data, geoms)
    return float(np.linalg.norm(pts[:, :2] - data.xpos[root][:2], axis=1).max()) if len(pts) else 0.0


def support_height(model: mujoco.MjModel, data: mujoco.MjData, xy: np.ndarray, surface: np.ndarray) -> float | None:
    """The height of the scene's support surface (`surface`: its geom ids) straight below `xy`, or None where a ray
    cast down from above hits something else first (an object, a fixture) or nothing."""
    geom_id = np.zeros(1, np.int32)
    visible = np.array([0, 1, 0, 0, 0, 0], np.uint8)
    top = 3.0
    dist = mujoco.mj_ray(model, data, np.array([xy[0], xy[1], top]), np.array([0.0, 0.0, -1.0]), visible, 1, -1,
                         geom_id)
    if dist < 0 or int(geom_id[0]) not in set(surface.tolist()):
        return None
    return top - float(dist)


def place_objects(model: mujoco.MjModel, data: mujoco.MjData, objects: list[tuple[str, int]],
                  radius: dict[str, float], new: list[str], surface: np.ndarray, rng: np.random.Generator,
                  margin: float = 0.05, tries: int = 200) -> np.ndarray:
    """Stand each object named in `new` (the layout axis's added ones) at a random free spot of the support surface
    among the others: in the box the other objects span, grown by `margin` m, where a ray down meets the surface
    first, no closer to any object than their radii and 1 cm allow (else the spot with the most room found). Its
    orientation stays. -> the (len(new), 2) spots."""
    adr = dict(objects)
    placed = [n for n, _ in objects if n not in new]
    if not placed:
        raise ValueError("layout: expected objects of the task's own to place the added ones among, found none")
    mujoco.mj_forward(model, data)
    lift = {n: _bottom_offset(model, data, object_root(model, n), data.qpos[adr[n] + 2]) for n in new}
    xy = {n: np.array(data.qpos[adr[n]:adr[n] + 2]) for n in placed}
    pts = np.stack(list(xy.values()))
    low, high = pts.min(0) - margin, pts.max(0) + margin
    spots = []
    for name in new:
        others = np.stack([xy[n] for n in placed])
        need = np.array([radius[n] for n in placed]) + radius[name] + 0.01
        best, best_room, best_z = None, -np.inf, None
        for _ in range(tries):
            cand = rng.uniform(low, high)
            room = float(np.min(np.linalg.norm(others - cand, axis=1) - need))
            height = support_height(model, data, cand, surface) if room > best_room else None  # a ray only if better
            if height is None:
                continue
            best, best_room, best_z = cand, room, height
            if room >= 0:
                break
        if best is None:  # no spot of the surface in the box: it stays where the scene put it
            continue
        data.qpos[adr[name]:adr[name] + 3] = [best[0], best[1], best_z + lift[name] + 0.002]
        xy[name] = best
        placed.append(name)
        spots.append(best)
    data.qvel[:] = 0.0
    return np.stack(spots) if spots else np.zeros((0, 2))


def pick_material(tabletop_name: str | None) -> str | None:
    """The background axis draws a tabletop material name (or None); map it onto one of ARENA_MATERIALS."""
    from worldpilot.sim.perturbations import BACKGROUND_ALTERNATIVES

    if tabletop_name is None:
        return None
    return ARENA_MATERIALS[BACKGROUND_ALTERNATIVES.index(tabletop_name) % len(ARENA_MATERIALS)]


# randomize="visual"'s cameras (docs/protocol.md): only closer than the base view. The camera axis's worldpilot style
# orbits the base view's pivot at a distance scale >= 1; its official style (`plus.camera_pose`, LIBERO-Plus's own
# instances too) turns the camera about axes through LIBERO-Plus's PIVOT and scales its distance from PIVOT by
# S / 100 >= 1. A training camera is drawn in the tabletop's closer region (TRAIN_CAMERA_REGIONS[1]) and kept only
# when it is within TRAIN_CAMERA_MAX_RATIO of the base view's distance from both points (`camera_distance_ratios`),
# else redrawn (TRAIN_CAMERA_TRIES draws, then the base view, the unperturbed one, is kept).
TRAIN_CAMERA_MAX_RATIO = 0.97
TRAIN_CAMERA_TRIES = 20


def train_camera_regions() -> tuple[dict, ...]:
    from worldpilot.sim.perturbations import TRAIN_CAMERA_REGIONS

    return TRAIN_CAMERA_REGIONS[1:]  # |azimuth| <= 60, |elevation| <= 15 deg, distance x0.80-0.97


def camera_distance_ratios(position, base: CameraPose) -> tuple[float, float]:
    """How far a camera at `position` is from the base view's pivot and from LIBERO-Plus's PIVOT, each over the
    base view's own distance from it."""
    from worldpilot.sim.libero.plus import PIVOT

    pos, base_pos, lookat = np.asarray(position, float), base.position(), np.asarray(base.lookat, float)
    return (float(np.linalg.norm(pos - lookat) / np.linalg.norm(base_pos - lookat)),
            float(np.linalg.norm(pos - PIVOT) / np.linalg.norm(base_pos - PIVOT)))


def train_visual_draws(rng: np.random.Generator, pose: CameraPose) -> tuple[dict, CameraPose]:
    """One training-pool randomization (`perturbations.train_suite_draws`, the camera closer than the base view
    `pose`: TRAIN_CAMERA_MAX_RATIO above) -> (its draws, the camera draw kept among them; the camera pose)."""
    from worldpilot.sim.perturbations import train_camera_draw, train_suite_draws

    regions = train_camera_regions()
    d = train_suite_draws(rng, regions)
    cam = d
    for _ in range(TRAIN_CAMERA_TRIES):
        moved = CameraPose(tuple(float(v) for v in np.asarray(pose.lookat) + cam["lookat_jitter"]), pose.distance,
                           pose.azimuth, pose.elevation)
        moved = moved.orbit(cam["d_azimuth"], cam["d_elevation"], cam["distance_scale"]).look_offset(*cam["look"])
        if max(camera_distance_ratios(moved.position(), pose)) <= TRAIN_CAMERA_MAX_RATIO:
            return {**d, **cam}, moved
        cam = train_camera_draw(rng, regions)
    return {**d, "lookat_jitter": np.zeros(3), "d_azimuth": 0.0, "d_elevation": 0.0, "distance_scale": 1.0,
            "look": (0.0, 0.0)}, pose


def randomize_visual(model: mujoco.MjModel, geoms: tuple[np.ndarray, np.ndarray], rng: np.random.Generator,
                     pose: CameraPose) -> CameraPose:
    """randomize="visual" (a pretraining corpus) from the training pool only (docs/protocol.md;
    `train_visual_draws`): the lights in TRAIN_LIGHT_REGIONS, the surface / room on their own materials, dimmed
    (TRAIN_DIM; the background axis swaps in the arena's materials), the camera closer than the base view `pose`.
    Edits `model`, returns the camera pose."""
    from worldpilot.sim.metaworld.scene import set_light

    d, moved = train_visual_draws(rng, pose)
    set_light(model, float(np.exp(d["log_intensity"])), d["tint"], d["tint_strength"], d["axis"],
              float(np.deg2rad(d["angle_deg"])))
    set_background(model, geoms, None, d["dims"][0], None, d["dims"][1])
    return moved
