#!/usr/bin/env bash
# Refresh the charting library shipped with the dashboard (no CDN: the lab may be offline).
set -euo pipefail
version="${1:-1.6.32}"
tmp=$(mktemp -d)
(cd "$tmp" && npm pack "uplot@$version" >/dev/null && tar xzf "uplot-$version.tgz")
dest="$(dirname "$0")/../src/hmi_client/dashboard/static"
cp "$tmp/package/dist/uPlot.iife.min.js" "$tmp/package/dist/uPlot.min.css" "$dest/"
cp "$tmp/package/LICENSE" "$dest/uPlot.LICENSE"
echo "uPlot $version vendored into $dest"
