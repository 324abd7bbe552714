#!/bin/bash
# Train short runs at another commit and at this checkout with one seed; say whether each metrics.csv is byte-identical.
# Usage: scripts/same_metrics.sh REV [OUT]   (run from the repository root, with the project's venv active)
# Each line of CASES is a set of scarlib-train overrides on top of experiment=tiny.
set -euo pipefail
rev=${1:?usage: scripts/same_metrics.sh REV [OUT]}
out=$(realpath -m "${2:-outputs/same_metrics}")
root=$(pwd)
if [ -e "$out" ] && [ -n "$(ls -A "$out")" ]; then  # its case directories would be refused, their old files compared
  echo "error: OUT=$out is not empty; choose another" >&2
  exit 2
fi
mkdir -p "$out"
tmp=$(mktemp -d)
trap 'git -C "$root" worktree remove --force "$tmp/tree" >/dev/null 2>&1 || true; rm -rf "$tmp"' EXIT
git worktree add -q --detach "$tmp/tree" "$rev"
# The editable install maps scarlib, scarlib.algorithms, .tasks and .conf to this checkout; the other commit's
# process drops that mapping (sitecustomize) and finds its own packages through links in its tree.
mkdir "$tmp/site"
echo 'import sys; sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in repr(f).lower()]' \
  > "$tmp/site/sitecustomize.py"
for pkg in algorithms tasks conf; do ln -s "$tmp/tree/$pkg" "$tmp/tree/scarlib/$pkg"; done
CASES=${CASES:-"trainer.iterations=4
algorithm=ppo
algorithm=vdn
task=leader observation=leader_crowding
mode=dtde
task=leader algorithm=ppo algorithm.critic=centralized"}
i=0
status=0
while read -r args; do
  i=$((i + 1))
  # shellcheck disable=SC2086  # each case is a list of overrides
  (cd "$tmp" && PYTHONPATH="$tmp/site:$tmp/tree" scarlib-train experiment=tiny $args seed=3 progress=false \
    threads=1 hydra.run.dir="$out/case$i.before" > "$out/case$i.before.log" 2>&1)
  # shellcheck disable=SC2086
  scarlib-train experiment=tiny $args seed=3 progress=false threads=1 hydra.run.dir="$out/case$i.now" \
    > "$out/case$i.now.log" 2>&1
  a=$out/case$i.before/metrics.csv b=$out/case$i.now/metrics.csv
  if cmp -s "$a" "$b"; then
    echo "case $i [$args]: identical ($(sha256sum < "$b" | cut -c1-12), $(($(wc -l < "$b") - 1)) iterations)"
  else
    echo "case $i [$args]: DIFFERENT (diff $a $b)"
    status=1
  fi
done <<< "$CASES"
exit $status
