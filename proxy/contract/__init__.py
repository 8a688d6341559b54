"""Contracts and their calibration: the Contract (model.py) and its soft tier and alarm calibration (tiers.py),
split-conformal calibration from demonstrations (calibrate.py, calibrate_tiers.py, conformal.py) and its report.
"""
