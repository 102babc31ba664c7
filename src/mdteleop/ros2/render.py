"""A small camera picture of a state frame: the side view of the tool over the object (JPEG).

Used by ``ros2-sim`` (its camera images) and by the bag export (``/video/image`` from the
logged frame records), so that a ROS 2 viewer has an image to show. The picture is drawn
from what the frame record says (tool position, contact, deformation), nothing else.
"""

from __future__ import annotations

import io

import numpy as np

W, H = 160, 120  # [px]
SPAN_M = 0.16  # horizontal field of view [m]
ABOVE_M = 0.12  # shown above the surface [m]
BELOW_M = 0.03  # shown below it [m]


def frame_image(x_m: tuple[float, float, float], contact: bool, depth_m: float, surface_z_m: float,
                frame: int = 0, quality: int = 80) -> bytes:
    """JPEG bytes of the side view (x horizontal, z up) of the tool at ``x_m`` [m] over a surface at
    height ``surface_z_m`` [m], dented by ``depth_m`` [m] under the tool when ``contact``."""
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (W, H), (235, 238, 242))
    d = ImageDraw.Draw(img)
    px_per_m = H / (ABOVE_M + BELOW_M)

    def py(z: float) -> float:
        return (surface_z_m + ABOVE_M - z) * px_per_m

    def px(x: float) -> float:  # the tool stays in the picture: x clamped to the field of view
        return W / 2 + max(-SPAN_M / 2, min(SPAN_M / 2, x)) * W / SPAN_M

    xs = np.linspace(0, W, 33)
    tx = px(float(x_m[0]))
    dent = max(0.0, float(depth_m)) if contact else 0.0
    top = [(float(u), py(surface_z_m) + dent * px_per_m * float(np.exp(-((u - tx) / 12.0) ** 2))) for u in xs]
    d.polygon([(0, H), *top, (W, H)], fill=(190, 120, 110) if contact else (170, 150, 140))
    r = 5
    ty = py(float(x_m[2])) - r
    d.ellipse((tx - r, ty - r, tx + r, ty + r), fill=(200, 30, 30) if contact else (40, 60, 160))
    d.line((tx, 0, tx, ty - r), fill=(90, 90, 90), width=2)
    d.text((3, 2), f"{frame}", fill=(20, 20, 20))
    out = io.BytesIO()
    img.save(out, format="JPEG", quality=quality)
    return out.getvalue()
