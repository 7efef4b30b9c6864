// Bundles src/main.js with three.js into dist/viewer.js (or the path given as the first
// argument), which `aobake serve` embeds and serves at /viewer/viewer.js. The output is
// committed so that building aobake needs no Node.js; tests/viewer.rs rebuilds it into a
// temporary file and fails when the committed bundle is stale.
import { build } from 'esbuild';
import { fileURLToPath } from 'node:url';
import { dirname, join } from 'node:path';

const here = dirname(fileURLToPath(import.meta.url));
const outfile = process.argv[2] ?? join(here, 'dist', 'viewer.js');

await build({
  entryPoints: [join(here, 'src', 'main.js')],
  bundle: true,
  minify: true,
  format: 'esm',
  target: 'es2020',
  // three.js's MIT notice stays in the bundle.
  legalComments: 'eof',
  outfile,
  logLevel: 'warning',
});
