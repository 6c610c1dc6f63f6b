# Installed as /etc/profile.d/gp2e-venv.sh by deploy/Dockerfile. The Ray cluster launcher runs every
# command in the container through a login shell, and Debian's /etc/profile resets PATH, which would
# drop the image's ENV PATH: login shells read this file after it, so `ray`, `python` and `pip` are the
# project's own there too.
export VIRTUAL_ENV=/app/.venv
export PATH="/app/.venv/bin:$PATH"
