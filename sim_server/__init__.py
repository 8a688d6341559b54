"""Simulated robots (PushT, ALOHA) that act as openpi robot clients; run folders, demo, experiments."""
