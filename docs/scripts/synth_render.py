"""3D render of a phantom's surfaces for docs/synth.md (pyvista, off-screen).

Usage: python docs/scripts/synth_render.py PHANTOM_DIR
"""

import sys
from pathlib import Path

import numpy as np
import pyvista as pv

from phantomgen.core.folder import read_phantom

pv.OFF_SCREEN = True
phantom = read_phantom(sys.argv[1], validate=False)


def poly(name):
    s = phantom.surface(name)
    return pv.PolyData(s.vertices, np.hstack([np.full((len(s.faces), 1), 3), s.faces]).ravel())


camera = [(260, -260, 120), (40, 0, 0), (0, 0, 1)]
pl = pv.Plotter(off_screen=True, window_size=(1100, 550), shape=(1, 2))
pl.subplot(0, 0)
pl.add_mesh(poly("breast"), color="#d8a080", smooth_shading=True)
pl.add_text("breast (skin) surface", font_size=10)
pl.camera_position = camera
pl.subplot(0, 1)
pl.add_mesh(poly("breast"), color="#d8a080", opacity=0.12)
pl.add_mesh(poly("fgt25"), color="#e08080", opacity=0.35, smooth_shading=True)
pl.add_mesh(poly("fgt100"), color="#600010", smooth_shading=True)
pl.add_text("fgt25 (translucent) and fgt100", font_size=10)
pl.camera_position = camera
pl.screenshot(str(Path(__file__).resolve().parents[1] / "img" / "synth_surfaces.png"))
