# Sourced by bench/warp_parts.sh and bench/warp_slim.sh: what one device call can carry, and the warp-lang wheel
# reassembled from the .warp1..N parts with its SHA256 checked.
limit=$((64 * 1024 * 1024))
tree=$(git ls-files -z | du -cb --files0-from=- | tail -1 | cut -f1)
room=$((limit - tree - 1000 * 1000))  # what one call can carry besides the tree (1 MB spare for untracked files)
name=$(cat .warp1/NAME)
sha=$(cat .warp[0-9]*/SHA256)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
cat $(ls .warp[0-9]*/part.* | sort -t/ -k2) > "$tmp/$name"
(cd "$tmp" && echo "$sha  $name" | sha256sum -c --quiet)
