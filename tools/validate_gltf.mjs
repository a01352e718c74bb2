#!/usr/bin/env node
// Validate glTF / GLB files with the Khronos glTF validator (npm `gltf-validator`).
// Usage: node tools/validate_gltf.mjs FILE.glb [...]
// Prints each file's full validation report as one JSON line (JSON Lines, in argument
// order). Exit status: 0 clean, 1 if any file has errors, 2 on usage / unreadable input.
import { readFile } from 'node:fs/promises';
import { basename } from 'node:path';
import validator from 'gltf-validator';

async function report(file) {
  const bytes = new Uint8Array(await readFile(file));
  // maxIssues 0 = report every issue; no timestamp keeps reports reproducible.
  return validator.validateBytes(bytes, { uri: basename(file), maxIssues: 0, writeTimestamp: false });
}

const files = process.argv.slice(2);
if (files.length === 0) {
  console.error('usage: node tools/validate_gltf.mjs FILE.glb [...]');
  process.exit(2);
}
let errors = 0;
for (const file of files) {
  try {
    const result = await report(file);
    process.stdout.write(JSON.stringify(result) + '\n');
    errors += result.issues.numErrors;
  } catch (error) {
    // Unreadable file, or the validator could not even detect glTF / GLB.
    console.error(`${file}: ${error}`);
    process.exit(2);
  }
}
process.exit(errors > 0 ? 1 : 0);
