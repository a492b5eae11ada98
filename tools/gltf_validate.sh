#!/usr/bin/env bash
# Checks glTF files with the official Khronos glTF-Validator (npm package gltf-validator, run by
# Node.js). Exits non-zero if any file has an error. Optional for CI: needs node and, on first use,
# the npm registry (the package is unpacked once into $GLTF_VALIDATOR_DIR).
#
#   tools/gltf_validate.sh city/city.gltf [more.gltf|more.glb ...]
#   GLTF_VALIDATOR_VERBOSE=1 tools/gltf_validate.sh x.gltf   # also list warnings, infos and hints
set -euo pipefail

if [ $# -eq 0 ]; then
    echo "usage: $0 FILE.gltf|FILE.glb [...]" >&2
    exit 2
fi
command -v node >/dev/null || { echo "error: node is not installed (apt-get install nodejs npm)" >&2; exit 2; }

VERSION=2.0.0-dev.3.10
DIR=${GLTF_VALIDATOR_DIR:-${XDG_CACHE_HOME:-$HOME/.cache}/stylecity/gltf-validator-$VERSION}
if [ ! -f "$DIR/package/index.js" ]; then
    mkdir -p "$DIR"
    (cd "$DIR" && npm pack --silent "gltf-validator@$VERSION" >/dev/null && tar xzf "gltf-validator-$VERSION.tgz")
fi

node - "$DIR/package" "$@" <<'JS'
const fs = require("fs");
const path = require("path");
const [validatorDir, ...files] = process.argv.slice(2);
const validator = require(validatorDir);
const verbose = process.env.GLTF_VALIDATOR_VERBOSE === "1";
(async () => {
    let failed = false;
    for (const file of files) {
        const full = path.resolve(file);
        const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(full)), {
            uri: path.basename(full),
            maxIssues: 1000,
            externalResourceFunction: (uri) =>
                new Promise((resolve, reject) => {
                    fs.readFile(path.resolve(path.dirname(full), decodeURIComponent(uri)), (err, data) =>
                        err ? reject(err.toString()) : resolve(new Uint8Array(data)));
                }),
        });
        const i = report.issues;
        console.log(`${file}: errors=${i.numErrors} warnings=${i.numWarnings} infos=${i.numInfos} hints=${i.numHints} validator=${report.validatorVersion}`);
        for (const m of i.messages) {
            // severity: 0 error, 1 warning, 2 info, 3 hint
            if (m.severity === 0 || verbose) {
                console.log(`  [${["error", "warning", "info", "hint"][m.severity]}] ${m.code} ${m.pointer || ""}: ${m.message}`);
            }
        }
        failed = failed || i.numErrors > 0;
    }
    process.exit(failed ? 1 : 0);
})().catch((e) => { console.error(`error: ${e}`); process.exit(2); });
JS
