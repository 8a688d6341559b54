"""Monitor selection: AUROC and the other statistics (stats.py), the ranking behind POST /v1/monitors/select
(ranking.py).
"""
