"""``lab``: work measured and not adopted by the shipped results (``lab/NOTES.md`` has the numbers).

It sits above ``learn`` (``fwuav_drake`` <- ``expert`` <- ``learn`` <- ``lab``) and nothing below
imports it (``tests/test_layering.py``). Its command line is ``fwuav lab ...``.
"""
