"""Data: the synthetic BOP engine (`synth`, `render`, `scenes`, `objects`, `bop_writer`), the BOP
reader (`bop`), the torch crop dataset (`dataset`, the only module here that imports torch) and its
augmentation (`augment`). Importing this package imports none of them.
"""
