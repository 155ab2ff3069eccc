"""The synthetic data engine: built-in and BOP meshes, the renderer, scene sampling, the BOP writer.

`objects` (meshes), `render` (moderngl on headless EGL), `scenes` (scene distributions), `generate`
(a BOP dataset from them), `bop_writer`, `contact_sheet`, `moving_scene` (the demo's live source).
"""
