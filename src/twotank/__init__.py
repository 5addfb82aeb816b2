"""The two-tank rig as pure math: the plant's equations (``plant``), the PLC's control scheme on
it (``cascade``: the level loop onto the flow loop, one scan at a time), the family of tanks
(``family``) and the batched simulator of many of them (``batch``).

The soft-PLC runs ``cascade.scan`` behind its register image; the batched simulator runs the
same functions on arrays, one tank a column. Nothing here does I/O.
"""
