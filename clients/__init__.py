"""The robot side: simulated robots (PushT, ALOHA) as openpi robot clients, the episode runner and run folders."""
