"""Looking at the arm: a live browser view over Zenoh, a static model viewer, PNG renders.

- :mod:`viewer.render` (with :mod:`viewer.raster`): offscreen PNG pictures of a URDF or a
  sequence, with no display and no GPU;
- :mod:`viewer.scene`: the viser scene and panel of one arm, fed by whoever owns it;
- :mod:`viewer.live`: the Zenoh client that feeds the scene from a running system;
- :mod:`viewer.static`: a model viewer with joint sliders, with no services running.

Only :mod:`viewer.render` and :mod:`viewer.raster` load without viser and Zenoh.
"""
