// A KTX2 file read by ktx-parse (npm): node read_ktx2.mjs FILE.ktx2 -> JSON with the header,
// the data format descriptor, the key/value data and each level's bytes (base64).
import fs from 'node:fs';
import { read } from 'ktx-parse';

const container = read(new Uint8Array(fs.readFileSync(process.argv[2])));
const { levels, keyValue, ...header } = container;
const text = {};
for (const [k, v] of Object.entries(keyValue)) text[k] = typeof v === 'string' ? v : Buffer.from(v).toString('base64');
process.stdout.write(JSON.stringify({
  ...header,
  keyValue: text,
  levels: levels.map((l) => ({ uncompressedByteLength: l.uncompressedByteLength,
    data: Buffer.from(l.levelData.buffer, l.levelData.byteOffset, l.levelData.byteLength).toString('base64') })),
}));
