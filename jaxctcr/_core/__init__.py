"""The core objects: systems, their forms and their validation."""
