"""Render meshes made of boxes.

A software GL renderer pays per draw call, so furniture built from several collision boxes (the open box,
the drawer, the room) is drawn as one mesh each, while the boxes themselves stay as invisible collision geoms.
Faces get their own vertices and normals so the shading stays flat, and texture coordinates in metres.
"""

from __future__ import annotations

Box = tuple[tuple[float, float, float], tuple[float, float, float]]  # (centre, half sizes)


def _fmt(values) -> str:
    return " ".join(f"{v:.5g}" for v in values)


def boxes_mesh(name: str, boxes: list[Box], uv_scale: float = 1.0) -> str:
    """An MJCF `<mesh>` asset that is the union of `boxes` (outward faces, counter-clockwise winding)."""
    verts: list[float] = []
    normals: list[float] = []
    uvs: list[float] = []
    faces: list[int] = []
    for centre, half in boxes:
        for a in range(3):
            for s in (1.0, -1.0):
                u, v = (a + 1) % 3, (a + 2) % 3
                if s < 0:
                    u, v = v, u  # keeps e_u x e_v along the outward normal
                base = len(verts) // 3
                for cu, cv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                    p = list(centre)
                    p[a] += s * half[a]
                    p[u] += cu * half[u]
                    p[v] += cv * half[v]
                    verts += p
                    n = [0.0, 0.0, 0.0]
                    n[a] = s
                    normals += n
                    uvs += [p[u] * uv_scale, p[v] * uv_scale]
                faces += [base, base + 1, base + 2, base, base + 2, base + 3]
    return (
        f'<mesh name="{name}" vertex="{_fmt(verts)}" normal="{_fmt(normals)}" texcoord="{_fmt(uvs)}"'
        f' face="{" ".join(map(str, faces))}"/>'
    )


def box_geoms(prefix: str, boxes: list[Box], cls: str) -> str:
    """Invisible collision geoms for `boxes` (class `cls` decides contacts and friction)."""
    out = []
    for i, (c, h) in enumerate(boxes):
        out.append(f'<geom name="{prefix}{i}" class="{cls}" type="box" pos="{_fmt(c)}" size="{_fmt(h)}" group="3"/>')
    return "".join(out)
