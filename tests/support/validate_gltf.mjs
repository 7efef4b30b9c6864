// Validates one .glb / .gltf file with the Khronos glTF-Validator and prints the full report
// (JSON) on stdout. Exit status: 0 when a report was produced, whatever it says (the caller reads
// issues.numErrors); 2 on bad arguments or when the validator could not run at all.
//
//   node tests/support/validate_gltf.mjs FILE
//
// Needs `npm ci` (or `npm install`) in tests/support. Used by tests/common/validator.rs.

import { readFile } from 'node:fs/promises';
import { createRequire } from 'node:module';
import path from 'node:path';

const require = createRequire(import.meta.url);

async function main() {
    const file = process.argv[2];
    if (!file || process.argv.length > 3) {
        console.error('usage: node validate_gltf.mjs FILE.glb|FILE.gltf');
        return 2;
    }
    let validator;
    try {
        validator = require('gltf-validator');
    } catch (e) {
        console.error(`gltf-validator is not installed (run npm ci in ${path.dirname(new URL(import.meta.url).pathname)}): ${e.message}`);
        return 2;
    }
    const fullPath = path.resolve(file);
    const dir = path.dirname(fullPath);
    const bytes = new Uint8Array(await readFile(fullPath));
    const report = await validator.validateBytes(bytes, {
        uri: path.basename(fullPath),
        maxIssues: 0, // unlimited
        writeTimestamp: false,
        // External buffers/images of a .gltf, resolved next to the file (data: URIs are handled
        // by the validator itself and never reach this function).
        externalResourceFunction: async (uri) => {
            const resolved = path.resolve(dir, decodeURIComponent(uri));
            return new Uint8Array(await readFile(resolved));
        },
    });
    process.stdout.write(JSON.stringify(report, null, 2) + '\n');
    return 0;
}

main().then(
    (code) => process.exit(code),
    (err) => {
        console.error(`validation could not run: ${err && err.stack ? err.stack : err}`);
        process.exit(2);
    },
);
