"""Headless OpenGL renderer of a house: RGB uint8 and metric z-depth float32, via moderngl on EGL.

One `Renderer` owns one standalone GL context (EGL, no display) and one off-screen framebuffer per
image size. Rendering is a pure function of (house, camera pose, camera config): no time, no
randomness, no anti-aliasing jitter, so the same state gives the same image.
"""

from __future__ import annotations

import numpy as np

from adageovln.envs.base import CameraConfig
from adageovln.envs.world.house import House
from adageovln.envs.world.mesh import house_mesh
from adageovln.envs.world.textures import texture_stack

_VERTEX = """
#version 330
uniform mat4 u_view;
uniform mat4 u_proj;
in vec3 in_pos; in vec3 in_normal; in vec3 in_color; in vec2 in_uv; in float in_layer;
out vec3 v_color; out vec2 v_uv; flat out float v_layer;
void main() {
    // faces are flat, so lighting is per vertex: two fixed lights, sky term, darker near the floor
    vec3 n = normalize(in_normal);
    float key = abs(dot(n, vec3(0.4759, 0.7932, 0.3701)));
    float fill = abs(dot(n, vec3(-0.7107, 0.3554, -0.5923)));
    float light = (0.42 + 0.33 * key + 0.15 * fill + 0.04 + 0.04 * n.y) * (0.85 + 0.15 * clamp(in_pos.y / 0.6, 0.0, 1.0));
    v_color = in_color * light;
    v_uv = in_uv; v_layer = in_layer;
    gl_Position = u_proj * u_view * vec4(in_pos, 1.0);
}
"""
_FRAGMENT = """
#version 330
uniform sampler2DArray u_tex;
in vec3 v_color; in vec2 v_uv; flat in float v_layer;
out vec4 out_color;
void main() {
    out_color = vec4(v_color * texture(u_tex, vec3(v_uv, v_layer)).r, 1.0);
}
"""

INSTALL_HINT = (
    "The built-in world renders with moderngl on a headless EGL context (Mesa). Install the EGL/GL "
    "libraries (Debian/Ubuntu: `apt-get install -y libegl1 libgl1-mesa-dri libegl-mesa0`) and "
    "`pip install moderngl` (the `world` extra)."
)


def create_context():
    """A standalone moderngl context on EGL; raises RuntimeError naming what to install."""
    try:
        import moderngl
    except ImportError as exc:
        raise RuntimeError(f"moderngl is not installed ({exc}). {INSTALL_HINT}") from exc
    try:
        return moderngl.create_standalone_context(backend="egl")
    except Exception as exc:  # moderngl raises plain Exception subclasses from glcontext
        raise RuntimeError(f"cannot create a headless OpenGL context on EGL ({exc}). {INSTALL_HINT}") from exc


def projection_matrix(camera: CameraConfig) -> np.ndarray:
    """OpenGL clip-from-camera float64 [4, 4] that matches `camera.intrinsics()` exactly."""
    k = camera.intrinsics()
    w, h, n, f = camera.width, camera.height_px, camera.near, camera.far
    p = np.zeros((4, 4))
    p[0, 0] = 2.0 * k[0, 0] / w
    p[1, 1] = 2.0 * k[1, 1] / h
    p[0, 2] = 1.0 - 2.0 * k[0, 2] / w
    p[1, 2] = 2.0 * k[1, 2] / h - 1.0
    p[2, 2] = -(f + n) / (f - n)
    p[2, 3] = -2.0 * f * n / (f - n)
    p[3, 2] = -1.0
    return p


class Renderer:
    """Renders houses from camera poses. Not thread-safe; one per process or worker."""

    def __init__(self) -> None:
        import moderngl

        self._moderngl = moderngl
        self.ctx = create_context()
        self.ctx.enable(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        self.program = self.ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        stack = texture_stack()
        layers, size, _ = stack.shape
        self.texture = self.ctx.texture_array((size, size, layers), 1, np.ascontiguousarray(stack).tobytes())
        self.texture.build_mipmaps()
        self.texture.filter = (moderngl.LINEAR_MIPMAP_NEAREST, moderngl.LINEAR)
        self.texture.repeat_x = True
        self.texture.repeat_y = True
        self.texture.use(0)
        self.program["u_tex"].value = 0
        self._house_name: str | None = None
        self._vao = None
        self._vbo = None
        self._targets: dict[tuple[int, int], tuple] = {}

    def set_house(self, house: House) -> None:
        """Upload the mesh of `house` (no-op when it is already loaded)."""
        if self._house_name == house.name and self._vao is not None:
            return
        if self._vao is not None:
            self._vao.release()
            self._vbo.release()
        verts = np.ascontiguousarray(house_mesh(house), dtype=np.float32)
        self._vbo = self.ctx.buffer(verts.tobytes())
        self._vao = self.ctx.vertex_array(
            self.program, [(self._vbo, "3f 3f 3f 2f 1f", "in_pos", "in_normal", "in_color", "in_uv", "in_layer")]
        )
        self._house_name = house.name
        self.num_triangles = len(verts) // 3

    def _target(self, w: int, h: int):
        key = (w, h)
        if key not in self._targets:
            color = self.ctx.renderbuffer((w, h), 4)
            depth = self.ctx.depth_renderbuffer((w, h))
            fbo = self.ctx.framebuffer(color_attachments=[color], depth_attachment=depth)
            self._targets[key] = (fbo, bytearray(w * h * 4), bytearray(w * h * 4))
        return self._targets[key]

    def render(self, camera_to_world: np.ndarray, camera: CameraConfig, with_depth: bool = True):
        """Render the loaded house.

        camera_to_world: float64 [4, 4] (OpenGL camera axes). Returns (rgb uint8 [H, W, 3], depth
        float32 [H, W] metric z-depth or None).
        """
        if self._vao is None:
            raise RuntimeError("Renderer.render called before set_house(house)")
        w, h = camera.width, camera.height_px
        fbo, color_buf, depth_buf = self._target(w, h)
        fbo.use()
        self.ctx.viewport = (0, 0, w, h)
        fbo.clear(0.0, 0.0, 0.0, 1.0, depth=1.0)
        view = np.linalg.inv(camera_to_world)
        self.program["u_view"].write(view.T.astype("f4").tobytes())
        self.program["u_proj"].write(projection_matrix(camera).T.astype("f4").tobytes())
        self._vao.render(self._moderngl.TRIANGLES)
        fbo.read_into(color_buf, components=4, attachment=0)
        rgb = np.frombuffer(color_buf, dtype=np.uint8).reshape(h, w, 4)[::-1, :, :3].copy()
        depth = None
        if with_depth:
            # depth buffer in [0, 1] -> metric z-depth: z = 2 n f / (f + n - (2 d - 1)(f - n))
            fbo.read_into(depth_buf, components=1, attachment=-1, dtype="f4")
            n, f = camera.near, camera.far
            depth = np.frombuffer(depth_buf, dtype=np.float32).reshape(h, w)[::-1].copy()
            depth *= np.float32(-2.0 * (f - n))
            depth += np.float32(2.0 * f)  # f + n - (2 d - 1)(f - n) = 2 f - 2 d (f - n)
            np.divide(np.float32(2.0 * n * f), depth, out=depth)
        return rgb, depth

    def close(self) -> None:
        self.ctx.release()
