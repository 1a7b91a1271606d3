"""Visual meshes with texture coordinates in metres.

PyBullet's primitive shapes stretch a texture once over each face, so an 8 m wall and a
0.4 m chair would show the same pattern at wildly different scales. These meshes repeat
the texture every ``TEXTURE_TILE_M`` metres instead, so surfaces look alike at every
size (which matters to a depth network trained on the frames). Collision shapes stay
PyBullet primitives; only the visual shapes use these meshes.
"""

from __future__ import annotations

import math

TEXTURE_TILE_M = 1.0  # one texture image covers 1 m x 1 m

Mesh = dict  # keyword arguments for createVisualShape(GEOM_MESH, ...)


def floor_mesh(half_x: float, half_y: float) -> Mesh:
    """A horizontal rectangle at z = 0 facing up."""
    hx, hy, t = half_x, half_y, TEXTURE_TILE_M
    return {"vertices": [[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]],
            "indices": [0, 1, 2, 0, 2, 3],
            "uvs": [[0, 0], [2 * hx / t, 0], [2 * hx / t, 2 * hy / t], [0, 2 * hy / t]],
            "normals": [[0, 0, 1]] * 4}


def box_mesh(half: tuple[float, float, float]) -> Mesh:
    """A box centred on the origin with half extents ``half`` (m), 4 vertices per face."""
    verts, uvs, normals, indices = [], [], [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            # (u, v, n) right-handed so that triangles wind counter-clockwise seen from outside
            a, b = (axis + 1) % 3, (axis + 2) % 3
            if sign < 0:
                a, b = b, a
            base = len(verts)
            for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = [0.0, 0.0, 0.0]
                p[axis], p[a], p[b] = sign * half[axis], su * half[a], sv * half[b]
                verts.append(p)
                uvs.append([(su + 1) * half[a] / TEXTURE_TILE_M,
                            (sv + 1) * half[b] / TEXTURE_TILE_M])
                n = [0.0, 0.0, 0.0]
                n[axis] = sign
                normals.append(n)
            indices += [base, base + 1, base + 2, base, base + 2, base + 3]
    return {"vertices": verts, "indices": indices, "uvs": uvs, "normals": normals}


def cylinder_mesh(radius: float, height: float, segments: int = 24) -> Mesh:
    """An upright cylinder centred on the origin: side wall plus top and bottom caps."""
    verts, uvs, normals, indices = [], [], [], []
    hz, t = height / 2.0, TEXTURE_TILE_M
    for i in range(segments + 1):  # the seam column is repeated so that u can wrap
        ang = 2.0 * math.pi * i / segments
        c, s = math.cos(ang), math.sin(ang)
        for z in (-hz, hz):
            verts.append([radius * c, radius * s, z])
            uvs.append([radius * ang / t, (z + hz) / t])
            normals.append([c, s, 0.0])
    for i in range(segments):
        b0, t0, b1, t1 = 2 * i, 2 * i + 1, 2 * i + 2, 2 * i + 3
        indices += [b0, b1, t1, b0, t1, t0]
    for z, nz in ((hz, 1.0), (-hz, -1.0)):
        centre = len(verts)
        verts.append([0.0, 0.0, z])
        uvs.append([0.0, 0.0])
        normals.append([0.0, 0.0, nz])
        for i in range(segments):
            ang = 2.0 * math.pi * i / segments
            verts.append([radius * math.cos(ang), radius * math.sin(ang), z])
            uvs.append([radius * math.cos(ang) / t, radius * math.sin(ang) / t])
            normals.append([0.0, 0.0, nz])
        for i in range(segments):
            j, k = centre + 1 + i, centre + 1 + (i + 1) % segments
            indices += [centre, j, k] if nz > 0 else [centre, k, j]
    return {"vertices": verts, "indices": indices, "uvs": uvs, "normals": normals}
