"""Scene sampling: one module per scene kind (`screen`: objects in front of the calibration screen; `tabletop`:
bodies settled on a table), the table from kind name to sampler (`kinds.KINDS`), and the records they return
(`records`: Scene, Instance, Distractor, Light, Tabletop). Hands `records.Scene` objects, in camera coordinates, to
the render stage (`dataset.Renderer` turns them into Blender jobs). Seeded per image: the same config, split seed
and image id give the same scene in any process.
"""
