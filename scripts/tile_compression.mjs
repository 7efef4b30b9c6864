// How much smaller a 3D Tiles output's tiles get (docs/formats.md, "3D Tiles output"): every
// tile's attribute buffer views raw, gzip, brotli; meshopt (lossless, EXT_meshopt_compression
// ATTRIBUTES mode); with normals as int8 and colours as uint16; and both.
//
//   aobake bake cloud.ply -o web/tileset.json
//   npm install --prefix /tmp/mo meshoptimizer@1.3.0 && cp scripts/tile_compression.mjs /tmp/mo/
//   node /tmp/mo/tile_compression.mjs web/tiles-*/
import { MeshoptEncoder } from 'meshoptimizer';
import fs from 'node:fs';
import zlib from 'node:zlib';
import path from 'node:path';
await MeshoptEncoder.ready;
const dir = process.argv[2];
const tiles = fs.readdirSync(dir).filter(f => f.endsWith('.glb'));
const sum = { raw: 0, gz: 0, mo: 0, mogz: 0, lossy: 0, lossygz: 0, br: 0, mobr: 0 };
const per = {};
for (const t of tiles) {
  const b = fs.readFileSync(path.join(dir, t));
  const jl = b.readUInt32LE(12);
  const j = JSON.parse(b.subarray(20, 20 + jl).toString());
  const binStart = 20 + jl + 8;
  j.accessors.forEach((a, i) => {
    const v = j.bufferViews[a.bufferView];
    const data = new Uint8Array(b.buffer, b.byteOffset + binStart + (v.byteOffset || 0), v.byteLength);
    const stride = v.byteStride || v.byteLength / a.count;
    const mo = MeshoptEncoder.encodeVertexBuffer(data.slice(), a.count, stride);
    const gz = (x) => zlib.gzipSync(x, { level: 9 }).length;
    const br = (x) => zlib.brotliCompressSync(x).length;
    const name = ['POSITION', 'NORMAL', 'COLOR_0', '_AO'][i];
    per[name] ??= { raw: 0, gz: 0, mo: 0, mogz: 0 };
    per[name].raw += data.length; per[name].gz += gz(data); per[name].mo += mo.length; per[name].mogz += gz(mo);
    sum.raw += data.length; sum.gz += gz(data); sum.mo += mo.length; sum.mogz += gz(mo);
    sum.br += br(data); sum.mobr += br(mo);
    // Lossy: normals octahedral 8-bit (stride 4), colours 16-bit unorm (stride 8), AO kept as float.
    let lossy = data;
    let lstride = stride;
    // Only views still in f32 (an older layout); quantized ones are encoded as they are.
    if (a.componentType !== 5126) {
      // nothing to quantize
    } else if (name === 'NORMAL') {
      const f = new Float32Array(data.buffer.slice(data.byteOffset, data.byteOffset + data.length));
      const f4 = new Float32Array(a.count * 4);
      for (let k = 0; k < a.count; k++) { f4[4*k] = f[3*k]; f4[4*k+1] = f[3*k+1]; f4[4*k+2] = f[3*k+2]; }
      lossy = MeshoptEncoder.encodeFilterOct(f4, a.count, 4, 8); lstride = 4;
    } else if (name === 'COLOR_0') {
      const f = new Float32Array(data.buffer.slice(data.byteOffset, data.byteOffset + data.length));
      const u = new Uint16Array(a.count * 4);
      for (let k = 0; k < f.length; k++) u[k] = Math.round(Math.min(1, Math.max(0, f[k])) * 65535);
      lossy = new Uint8Array(u.buffer); lstride = 8;
    }
    const lmo = MeshoptEncoder.encodeVertexBuffer(new Uint8Array(lossy), a.count, lstride);
    sum.lossy += lmo.length; sum.lossygz += gz(lmo);
  });
}
const mb = (x) => (x / 1e6).toFixed(2) + ' MB';
console.log(`tiles ${tiles.length}`);
for (const [k, v] of Object.entries(per)) console.log(k, 'raw', mb(v.raw), 'gzip', mb(v.gz), 'meshopt', mb(v.mo), 'meshopt+gzip', mb(v.mogz));
console.log('all: raw', mb(sum.raw), 'gzip', mb(sum.gz), 'brotli', mb(sum.br), 'meshopt', mb(sum.mo), 'meshopt+gzip', mb(sum.mogz), 'meshopt+brotli', mb(sum.mobr));
console.log('lossy filters (normals oct 8-bit, colours 16-bit) + meshopt', mb(sum.lossy), '+gzip', mb(sum.lossygz));

// Quantized without meshopt.
{
let raw = 0, gz = 0, br = 0;
for (const t of fs.readdirSync(dir).filter(f => f.endsWith('.glb'))) {
  const b = fs.readFileSync(path.join(dir, t));
  const jl = b.readUInt32LE(12); const j = JSON.parse(b.subarray(20, 20 + jl).toString());
  const binStart = 20 + jl + 8;
  j.accessors.forEach((a, i) => {
    const v = j.bufferViews[a.bufferView];
    let data = Buffer.from(b.subarray(binStart + (v.byteOffset || 0), binStart + (v.byteOffset || 0) + v.byteLength));
    if (a.componentType !== 5126) { /* already quantized */ } else if (i === 1) { const f = new Float32Array(data.buffer.slice(data.byteOffset, data.byteOffset + data.length)); const q = new Int8Array(a.count * 4);
      for (let k = 0; k < a.count; k++) for (let c = 0; c < 3; c++) q[4*k+c] = Math.round(f[3*k+c] * 127); data = Buffer.from(q.buffer); }
    if (a.componentType !== 5126) { /* already quantized */ } else if (i === 2) { const f = new Float32Array(data.buffer.slice(data.byteOffset, data.byteOffset + data.length)); const q = new Uint16Array(f.length);
      for (let k = 0; k < f.length; k++) q[k] = Math.round(Math.min(1, Math.max(0, f[k])) * 65535); data = Buffer.from(q.buffer); }
    raw += data.length; gz += zlib.gzipSync(data, { level: 9 }).length; br += zlib.brotliCompressSync(data).length;
  });
}
console.log('quantized: raw', (raw/1e6).toFixed(2), 'MB gzip', (gz/1e6).toFixed(2), 'MB brotli', (br/1e6).toFixed(2), 'MB');
}
