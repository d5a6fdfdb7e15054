# Sourced by the scripts that run RL-X itself (scripts/bench-rlx, scripts/compare-rlx): RL-X's own stack in
# .venv-rlx and its code from RLX_SOURCE. Needs $root (the repo), $scratch (a temporary folder) and $me (the
# calling script's name, for messages). Sets $py (RL-X's Python), $rlx_tree (a folder holding rl_x/ and
# experiments/) and $revision.
#   rlx_peer_setup RLX_SOURCE   RLX_SOURCE is a checkout of nico-bohlinger/RL-X or a bare git repository of it
#                               (the `fetch` tool's mirror), whose HEAD is exported first.
rlx_peer_setup() {
  local source_dir venv stamp want
  source_dir="$(cd "$1" && pwd)" || { echo "$me: no folder $1" >&2; exit 2; }
  venv="$root/.venv-rlx"
  stamp="$venv/.requirements.sha256"
  want="$(sha256sum "$root/scripts/requirements-rlx.txt" | cut -d' ' -f1)"
  if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    [ -x "$venv/bin/python" ] || "${PYTHON:-python3}" -m venv "$venv"
    echo "$me: installing scripts/requirements-rlx.txt into .venv-rlx" >&2
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$root/scripts/requirements-rlx.txt"
    echo "$want" >"$stamp"
  fi
  py="$venv/bin/python"
  if [ -d "$source_dir/rl_x" ]; then
    rlx_tree="$source_dir"
    revision=$(git -C "$source_dir" rev-parse --short HEAD 2>/dev/null || echo "unknown")
  else
    # A bare repository: export the code at HEAD. The fetch mirror lacks a few media blobs, so files are
    # written one by one and any blob that is absent is skipped (none of them is code).
    git --git-dir="$source_dir" rev-parse --verify HEAD >/dev/null 2>&1 ||
      { echo "$me: $1 is neither an RL-X checkout (no rl_x/) nor a git repository" >&2; exit 2; }
    rlx_tree="$scratch/rl-x"
    revision=$(git --git-dir="$source_dir" rev-parse --short HEAD)
    git --git-dir="$source_dir" ls-tree -r HEAD -- rl_x experiments/experiment.py |
      while read -r _ kind blob path; do
        [ "$kind" = blob ] || continue
        git --git-dir="$source_dir" cat-file -e "$blob" 2>/dev/null || continue
        mkdir -p "$rlx_tree/$(dirname "$path")"
        git --git-dir="$source_dir" cat-file blob "$blob" >"$rlx_tree/$path"
      done
  fi
  [ -f "$rlx_tree/experiments/experiment.py" ] ||
    { echo "$me: $rlx_tree has no experiments/experiment.py" >&2; exit 2; }
}
