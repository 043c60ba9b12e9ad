"""The `oaw` sub-commands: one module each, thin over the workflows."""
