"""The three-stage SFT curriculum (seed §3.2-3.3, appendix B): ``python -m training curriculum --config FILE``.

Modules, in the order data flows: ``config`` (the TOML settings), ``data`` (dataset folders), ``collator``
(tokenization, masks, batches), ``targets`` (Z_gt and its cache), ``model`` (LoRA / full fine-tune, injection, the
loss components, stage results), ``train`` (the stage loop), ``resume`` and ``metrics`` (what a run leaves on disk),
``cli``. Importing this package imports no torch; the submodules do.
"""
