"""rayinit inside other tools. ``rayinit.integrations.nerfstudio`` needs nerfstudio (``pip install
rayinit[nerfstudio]``); ``rayinit.integrations.cached_run`` is its nerfstudio-free logic."""
