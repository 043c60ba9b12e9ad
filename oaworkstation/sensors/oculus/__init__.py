"""sensors/oculus."""
