// The Khronos glTF-Validator (npm gltf-validator) on a .gltf file and its external resources:
// node validate_gltf.mjs FILE.gltf -> the validator's JSON report on stdout.
import fs from 'node:fs';
import path from 'node:path';
import validator from 'gltf-validator';

const file = path.resolve(process.argv[2]);
const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(file)), {
  uri: path.basename(file),
  maxIssues: 100,
  externalResourceFunction: (uri) => new Promise((resolve, reject) => {
    const target = path.resolve(path.dirname(file), decodeURIComponent(uri));
    fs.readFile(target, (err, data) => (err ? reject(err.toString()) : resolve(new Uint8Array(data))));
  }),
});
process.stdout.write(JSON.stringify(report));
