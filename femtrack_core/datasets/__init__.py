"""Adapters for the third-party data sets in ``../shared/data`` and what is built from them.

``shared_data`` locates the data; ``build_ssm`` builds the distal-femur SSM
from the LLP26 femurs; ``jtml`` is the JTML biplane example (its pose files,
the comparison with our tracker, the report).
"""
