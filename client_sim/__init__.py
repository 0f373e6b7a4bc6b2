"""Simulated device clients: separate processes that act as a user's hand and device."""
