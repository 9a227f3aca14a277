"""The learned virtual velocity sensor: EVC-Mamba and the Transformer baseline (PyTorch, CPU).

`mamba` / `transformer`: the models; `scan`: the vectorized selective scan; `nig`: the evidential
head and loss; `data`: drives to arrays; `train`: training and metrics; `export`: model bundles
(docs/model-bundle.md).
"""
