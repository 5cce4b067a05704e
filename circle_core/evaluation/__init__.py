"""Evaluation of generated reaching motion: the paper's Sec. 5.2 metrics and Tables 2/3
(``metrics``)."""
