"""Small, self-contained demonstrations of FP-DRL's claims that run on a CPU in minutes."""
