"""Data for training and evaluation: the BOP reader (`bop`), the torch crop dataset (`dataset`, with
`online`, crops rendered on the fly by the synthetic engine in `poselectr.synth`) and its augmentation
(`augment`). Importing this package imports none of them.
"""
