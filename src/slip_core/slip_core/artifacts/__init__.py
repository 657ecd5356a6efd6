"""Model files: safe writing, the manifest and its checked load, surrogates and deadbeat laws as arrays."""
