"""BOP datasets written: `writer` (the `render` job: scenes -> Blender -> BOP folders and JSONs), `annotate`
(mattes for the GT poses of an existing BOP dataset), the work units both run in (`work`: shards, chunks,
workers, records, the lock), the per-instance files (`instance_files`) and the object models (`models`). Hands a
dataset in the layout of CONVENTIONS.md, read through `matting_render.bop`, to `crosscheck`, the tools and
reflow6d.
"""
