"""APIVOT planner: the Qwen3-VL runtime with visual thoughts, the seed's prompts and the trace/action grammar.

Importing this package is cheap (no torch): the model runtime lives in ``planner.runtime`` and is imported on use.
"""
