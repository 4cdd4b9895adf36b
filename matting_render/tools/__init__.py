"""Tools on a finished dataset: contact sheets (`viz`), TOM-Net compositing over a new background and the Blender
render that validates it (`composite`). They read through `matting_render.bop` and hand images and reports to the
user.
"""
