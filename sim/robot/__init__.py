"""The simulated robot as a process (``vbm-robot --sim``): it speaks the key layout a real robot speaks."""
