"""The second renderer: every instance of a dataset rebuilt in Mitsuba 3 from its files alone and compared with its
matte (`compare`), the Mitsuba variant and libLLVM (`mitsuba_setup`), the Mitsuba scenes and renders
(`mitsuba_render`), and exact refraction through analytic shapes for the tests (`analytic`). Hands a report (JSON,
heatmaps, exit code) to the user.
"""
