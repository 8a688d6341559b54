"""Benchmarks (not tests). Run with ./dev bench [guard|proxy|dashboard|all]."""
