"""The control structure of the paper's Fig. 6: pure numpy blocks, one file per block.

Nothing in this package does I/O or knows the bus; parameters come in as dataclasses.
"""
