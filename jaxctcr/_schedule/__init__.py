"""Delay scheduling: where added delay makes the loop settle fastest, robustly."""
