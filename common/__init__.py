"""Code shared by the actors, the learner and the evaluator."""

import warnings

# SAPIEN 2 imports pkg_resources (setuptools is pinned below 81 for it); its deprecation warning is noise.
warnings.filterwarnings("ignore", message="pkg_resources is deprecated", category=UserWarning)
