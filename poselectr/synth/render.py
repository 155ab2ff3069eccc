"""OpenGL renderer for the synthetic engine: moderngl on a headless EGL context (Mesa llvmpipe).

One scene pass draws the background image and the objects into two colour attachments at once:
the shaded RGB and an instance-id buffer (1..254 for annotated objects, 255 for occluders), which
gives the visible masks exactly. Each annotated object is then drawn alone into an id-only buffer
sized to its projected extent, so its full silhouette (BOP's bbox_obj and px_count_all) is known
even where it leaves the frame, as BOP's calc_gt_info gets it from a larger render.

Camera model: OpenCV pinhole K with pixel centres at integer coordinates, so a model point that
`runtime.geometry.project_points` sends to (u, v) lands in pixel (round(u), round(v)). The GL
projection is built from K without flipping y, so GL's bottom row is the image's top row and the
read-back buffer is already in image order (no flip copy).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from poselectr.synth.objects import ObjectModel
from runtime.errors import PoselectrError

OCCLUDER_ID = 255
MAX_INSTANCES = 254

_OBJECT_VS = """
#version 330
uniform mat4 proj;
uniform mat3 rot;      // model -> camera rotation, scale folded in for occluders
uniform vec3 trans;    // [m]
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
out vec3 v_normal;
out vec3 v_color;
out vec3 v_pos;
void main() {
    vec3 p = rot * in_pos + trans;
    v_pos = p;
    v_normal = rot * in_normal;   // occluder scale is uniform, so normals stay parallel
    v_color = in_color;
    gl_Position = proj * vec4(p, 1.0);
}
"""

_OBJECT_FS = """
#version 330
uniform vec3 light_dir;     // unit vector from the surface toward the light, camera frame
uniform vec3 light_color;   // diffuse intensity per channel
uniform vec3 ambient;
uniform vec3 tint;
uniform float specular;     // strength of a white Blinn-Phong highlight (0: Lambert only)
uniform float shininess;
uniform float inst_id;      // id / 255
in vec3 v_normal;
in vec3 v_color;
in vec3 v_pos;
layout(location = 0) out vec4 out_color;
layout(location = 1) out float out_id;
void main() {
    // Two-sided: user meshes may have inconsistent winding; face the normal toward the camera.
    vec3 n = faceforward(normalize(v_normal), v_pos, normalize(v_normal));
    float lambert = max(dot(n, light_dir), 0.0);
    vec3 c = v_color * tint * (ambient + light_color * lambert);
    if (specular > 0.0) {
        vec3 h = normalize(light_dir - normalize(v_pos));  // half vector; the eye is at the origin
        c += specular * light_color * pow(max(dot(n, h), 0.0), shininess) * float(lambert > 0.0);
    }
    out_color = vec4(clamp(c, 0.0, 1.0), 1.0);
    out_id = inst_id;
}
"""

_MASK_FS = """
#version 330
layout(location = 0) out float out_id;
void main() { out_id = 1.0; }
"""

_BG_VS = """
#version 330
in vec2 in_xy;
out vec2 v_uv;
void main() {
    // Texture row 0 is the image's top row and GL's bottom row alike, so uv = xy mapped to [0,1].
    v_uv = 0.5 * (in_xy + 1.0);
    gl_Position = vec4(in_xy, 0.0, 1.0);
}
"""

_BG_FS = """
#version 330
uniform sampler2D bg;
in vec2 v_uv;
layout(location = 0) out vec4 out_color;
layout(location = 1) out float out_id;
void main() {
    out_color = vec4(texture(bg, v_uv).rgb, 1.0);
    out_id = 0.0;
}
"""


@dataclass(frozen=True)
class Light:
    """Lambertian light in the camera frame.

    Attributes:
        direction: (3,) unit vector from the surface toward the light (camera axes).
        color: (3,) diffuse intensity per RGB channel.
        ambient: (3,) ambient intensity per RGB channel.
        specular: strength of a Blinn-Phong highlight in the light's colour (0: none).
        shininess: its exponent (larger: smaller, sharper highlights).
    """

    direction: tuple[float, float, float] = (0.0, -0.5, -0.866)
    color: tuple[float, float, float] = (0.8, 0.8, 0.8)
    ambient: tuple[float, float, float] = (0.35, 0.35, 0.35)
    specular: float = 0.0
    shininess: float = 16.0


@dataclass(frozen=True)
class Placement:
    """One mesh in the scene.

    Attributes:
        mesh: index into the renderer's meshes.
        R: (3, 3) model-to-camera rotation.
        t: (3,) model-to-camera translation [m].
        scale: uniform scale applied to the mesh before R (occluders; 1 for objects).
        tint: (3,) multiplier of the vertex colours.
    """

    mesh: int
    R: np.ndarray
    t: np.ndarray
    scale: float = 1.0
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass
class SceneRender:
    """What one scene pass returns.

    Attributes:
        rgb: (H, W, 3) uint8 RGB image.
        ids: (H, W) uint8 instance ids: 0 background, k for the k-th object (1-based), 255
            occluders.
        depth: (H, W) float32 depth along the camera z axis [m], 0 on the background; None when
            not asked for.
    """

    rgb: np.ndarray
    ids: np.ndarray
    depth: np.ndarray | None


def projection_matrix(
    K: np.ndarray, width: int, height: int, near: float, far: float, offset: tuple[float, float] = (0.0, 0.0)
) -> np.ndarray:
    """OpenGL projection (4x4, row-major) reproducing the OpenCV camera K on a width x height window.

    Args:
        K: (3, 3) camera matrix [px].
        width, height: window size [px].
        near, far: clipping distances [m].
        offset: (ox, oy) frame pixel that the window's top-left pixel shows; windows that look at
            a part of the frame (or past its border) use the same K shifted by it.
    """
    fx, fy = K[0, 0], K[1, 1]
    cx, cy = K[0, 2] - offset[0], K[1, 2] - offset[1]
    skew = K[0, 1]
    # Pixel i covers [i - 0.5, i + 0.5] in OpenCV's convention and [i, i + 1] in GL window
    # coordinates, hence the + 0.5.
    return np.array(
        [
            [2 * fx / width, 2 * skew / width, 2 * (cx + 0.5) / width - 1, 0.0],
            [0.0, 2 * fy / height, 2 * (cy + 0.5) / height - 1, 0.0],
            [0.0, 0.0, (far + near) / (far - near), -2 * far * near / (far - near)],
            [0.0, 0.0, 1.0, 0.0],
        ]
    )


def create_context():
    """A headless OpenGL 3.3 context through EGL, with a fix-it message when there is none."""
    import moderngl

    try:
        return moderngl.create_standalone_context(backend="egl", require=330)
    except Exception as e:  # moderngl/glcontext raise plain Exceptions here
        raise PoselectrError(
            f"cannot create a headless OpenGL context through EGL ({e}); install Mesa EGL "
            f"(apt-get install libegl1 libgl1-mesa-dri libegl-mesa0)"
        ) from e


class Renderer:
    """Renders colour, instance ids, depth and full object masks for one image size.

    Args:
        meshes: the meshes a scene may place (objects first, then occluders, any order).
        width, height: image size [px].
        near, far: clipping distances [m].
    """

    def __init__(
        self, meshes: list[ObjectModel], width: int, height: int, near: float = 0.02, far: float = 10.0
    ) -> None:
        import moderngl

        self.width, self.height = int(width), int(height)
        self.near, self.far = float(near), float(far)
        self.ctx = create_context()
        self.ctx.enable(moderngl.DEPTH_TEST)
        self._moderngl = moderngl
        self.prog = self.ctx.program(vertex_shader=_OBJECT_VS, fragment_shader=_OBJECT_FS)
        self.mask_prog = self.ctx.program(vertex_shader=_OBJECT_VS, fragment_shader=_MASK_FS)
        self.bg_prog = self.ctx.program(vertex_shader=_BG_VS, fragment_shader=_BG_FS)
        quad = np.array([-1, -1, 1, -1, -1, 1, 1, 1], dtype="f4")
        self.bg_vao = self.ctx.vertex_array(self.bg_prog, [(self.ctx.buffer(quad.tobytes()), "2f", "in_xy")])
        self.bg_tex = self.ctx.texture((self.width, self.height), 3)
        self.bg_tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self.vaos = []
        self.mask_vaos = []
        # Hull vertices bound each mesh's projection cheaply (for the full-mask windows).
        self.hulls = []
        for m in meshes:
            vbo = self.ctx.buffer(np.ascontiguousarray(m.vertices, dtype="f4").tobytes())
            nbo = self.ctx.buffer(np.ascontiguousarray(m.normals, dtype="f4").tobytes())
            cbo = self.ctx.buffer((np.asarray(m.colors, dtype="f4") / 255.0).tobytes())
            ibo = self.ctx.buffer(np.ascontiguousarray(m.faces, dtype="i4").tobytes())
            self.vaos.append(
                self.ctx.vertex_array(
                    self.prog,
                    [(vbo, "3f", "in_pos"), (nbo, "3f", "in_normal"), (cbo, "3f", "in_color")],
                    index_buffer=ibo,
                    index_element_size=4,
                )
            )
            self.mask_vaos.append(
                self.ctx.vertex_array(self.mask_prog, [(vbo, "3f", "in_pos")], index_buffer=ibo, index_element_size=4)
            )
            self.hulls.append(_hull_points(m.vertices))
        size = (self.width, self.height)
        self.color_rb = self.ctx.renderbuffer(size, 3)
        self.id_rb = self.ctx.renderbuffer(size, 1)
        self.depth_rb = self.ctx.depth_renderbuffer(size)
        self.fbo = self.ctx.framebuffer(color_attachments=[self.color_rb, self.id_rb], depth_attachment=self.depth_rb)
        self._mask_size = (0, 0)
        self.mask_fbo = None

    def release(self) -> None:
        self.ctx.release()

    def _set_pose(self, prog, p: Placement) -> None:
        rot = np.asarray(p.R, dtype=np.float64) * float(p.scale)
        # GLSL mat3 uniforms are column-major: writing R's transpose row by row gives R.
        prog["rot"].write(np.ascontiguousarray(rot.T, dtype="f4").tobytes())
        prog["trans"].value = tuple(float(x) for x in np.asarray(p.t).reshape(3))

    def render(
        self,
        K: np.ndarray,
        placements: list[Placement],
        background: np.ndarray,
        light: Light,
        ids: list[int],
        with_depth: bool = False,
    ) -> SceneRender:
        """Draw a scene.

        Args:
            K: (3, 3) camera matrix [px].
            placements: meshes to draw, in any order (the depth test resolves overlaps).
            background: (H, W, 3) uint8 RGB image behind everything.
            light: the light.
            ids: one instance id per placement (1..254 objects, 255 occluders).
            with_depth: also read back metric depth.
        """
        if background.shape != (self.height, self.width, 3):
            raise ValueError(f"background must be {(self.height, self.width, 3)}, got {background.shape}")
        self.fbo.use()
        self.fbo.viewport = (0, 0, self.width, self.height)
        self.ctx.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.bg_tex.write(np.ascontiguousarray(background, dtype=np.uint8).tobytes())
        self.bg_tex.use(0)
        # Without the depth test the quad neither tests nor writes depth, so objects stay in front.
        self.ctx.disable(self._moderngl.DEPTH_TEST)
        self.bg_vao.render(self._moderngl.TRIANGLE_STRIP)
        self.ctx.enable(self._moderngl.DEPTH_TEST)
        proj = projection_matrix(K, self.width, self.height, self.near, self.far)
        self.prog["proj"].write(np.ascontiguousarray(proj.T, dtype="f4").tobytes())
        self.prog["light_dir"].value = tuple(float(x) for x in light.direction)
        self.prog["light_color"].value = tuple(float(x) for x in light.color)
        self.prog["ambient"].value = tuple(float(x) for x in light.ambient)
        self.prog["specular"].value = float(light.specular)
        self.prog["shininess"].value = float(light.shininess)
        for p, inst in zip(placements, ids):
            self._set_pose(self.prog, p)
            self.prog["tint"].value = tuple(float(x) for x in p.tint)
            self.prog["inst_id"].value = inst / 255.0
            self.vaos[p.mesh].render()
        rgb = np.frombuffer(self.fbo.read(components=3, attachment=0, alignment=1), dtype=np.uint8)
        idb = np.frombuffer(self.fbo.read(components=1, attachment=1, alignment=1), dtype=np.uint8)
        rgb = rgb.reshape(self.height, self.width, 3)
        idb = idb.reshape(self.height, self.width)
        depth = None
        if with_depth:
            d = np.frombuffer(self.fbo.read(attachment=-1, components=1, dtype="f4", alignment=1), dtype=np.float32)
            d = d.reshape(self.height, self.width).astype(np.float64)
            n, f = self.near, self.far
            z_ndc = 2.0 * d - 1.0
            z = 2.0 * f * n / ((f + n) - z_ndc * (f - n))
            depth = np.where(idb > 0, z, 0.0).astype(np.float32)
        return SceneRender(rgb=rgb, ids=idb, depth=depth)

    def projected_bbox(self, K: np.ndarray, placement: Placement) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) [px] bounding every pixel centre the placement can cover.

        Projected triangles lie inside the projection of the mesh's convex hull, so its hull
        vertices bound the silhouette exactly, and far faster than all vertices would.
        """
        hull = self.hulls[placement.mesh] * float(placement.scale)
        cam = hull @ np.asarray(placement.R, dtype=np.float64).T + np.asarray(placement.t, dtype=np.float64)
        if np.any(cam[:, 2] <= self.near):
            raise ValueError("object crosses the near plane; its silhouette is unbounded")
        uvw = cam @ np.asarray(K, dtype=np.float64).T
        uv = uvw[:, :2] / uvw[:, 2:3]
        return float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max())

    def full_mask(self, K: np.ndarray, placement: Placement) -> tuple[np.ndarray, tuple[int, int]]:
        """One object's whole silhouette, unoccluded and not cut by the frame border.

        Args:
            K: (3, 3) camera matrix [px].
            placement: the object.

        Returns:
            mask: (h, w) bool silhouette in a window that holds the whole projection.
            offset: (ox, oy) frame pixel of the window's top-left pixel (may be negative).
        """
        x0, y0, x1, y1 = self.projected_bbox(K, placement)
        ox, oy = int(np.floor(x0)) - 1, int(np.floor(y0)) - 1
        w = int(np.ceil(x1)) + 2 - ox
        h = int(np.ceil(y1)) + 2 - oy
        self._ensure_mask_fbo(w, h)
        self.mask_fbo.use()
        self.mask_fbo.viewport = (0, 0, w, h)
        self.ctx.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=(0, 0, w, h))
        proj = projection_matrix(K, w, h, self.near, self.far, offset=(ox, oy))
        self.mask_prog["proj"].write(np.ascontiguousarray(proj.T, dtype="f4").tobytes())
        self._set_pose(self.mask_prog, placement)
        self.mask_vaos[placement.mesh].render()
        raw = self.mask_fbo.read(viewport=(0, 0, w, h), components=1, attachment=0, alignment=1)
        buf = np.frombuffer(raw, dtype=np.uint8)
        return buf.reshape(h, w) > 0, (ox, oy)

    def _ensure_mask_fbo(self, w: int, h: int) -> None:
        if w <= self._mask_size[0] and h <= self._mask_size[1]:
            return
        # Grow in steps so a stream of slightly larger objects does not reallocate every time.
        size = (max(w, self._mask_size[0], self.width) + 256, max(h, self._mask_size[1], self.height) + 256)
        if self.mask_fbo is not None:
            self.mask_fbo.release()
        self.mask_fbo = self.ctx.framebuffer(
            color_attachments=[self.ctx.renderbuffer(size, 1)], depth_attachment=self.ctx.depth_renderbuffer(size)
        )
        self._mask_size = size


def _hull_points(vertices: np.ndarray) -> np.ndarray:
    v = np.asarray(vertices, dtype=np.float64)
    try:
        from scipy.spatial import ConvexHull

        return v[np.unique(ConvexHull(v).simplices)]
    except Exception:  # flat meshes have no 3D hull; all vertices bound the projection too
        return v


def limit_render_threads(threads: int = 1) -> None:
    """Ask llvmpipe for `threads` raster threads; must run before the context is created.

    With one worker process per core, llvmpipe's own threads (one per core by default) would
    oversubscribe the CPU.
    """
    os.environ["LP_NUM_THREADS"] = str(int(threads))
