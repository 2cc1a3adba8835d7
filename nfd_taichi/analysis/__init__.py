"""Locality analysis (paper Fig. 3): pixel-pair accumulation (``pairs``), correlation
curves C(d) and Ĉ(d) (``curves``), exp(-d/ξ) fits (``fit``), the figure, table and records of the report (``report``),
the whole analysis (``locality``)."""

from .curves import dataset_correlation, model_correlation
from .fit import fit_correlation_length
from .locality import analyse

__all__ = ["analyse", "dataset_correlation", "fit_correlation_length", "model_correlation"]
