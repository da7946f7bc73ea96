#!/usr/bin/env bash
# Check that every tracked C file (*.c, *.h) is formatted as .clang-format says.
# Prints the files that differ and exits 1 if any; else one line "c-format: N files ok".
# Fix a file with: clang-format -i FILE
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v clang-format >/dev/null 2>&1; then
    echo "c-format: clang-format not found (apt-get install clang-format)" >&2
    exit 2
fi

# a broken .clang-format would make every file "differ": say so instead
clang-format --dump-config >/dev/null

mapfile -t files < <(git ls-files '*.c' '*.h')
bad=()
for f in "${files[@]}"; do
    if ! clang-format --dry-run --Werror "$f" >/dev/null 2>&1; then
        bad+=("$f")
    fi
done

if [ ${#bad[@]} -gt 0 ]; then
    echo "c-format: ${#bad[@]} of ${#files[@]} files differ from .clang-format:"
    printf '  %s\n' "${bad[@]}"
    exit 1
fi
echo "c-format: ${#files[@]} files ok"
