// Runs the Khronos glTF validator on one .glb and prints its issue counts as JSON.
// Needs `npm install --prefix xtask/gltf gltf-validator` (the CLI tests skip it, saying so,
// when the package is not installed).
const validator = require('gltf-validator');
const fs = require('fs');
const bytes = new Uint8Array(fs.readFileSync(process.argv[2]));
validator.validateBytes(bytes).then((r) => {
  const i = r.issues;
  console.log(JSON.stringify({
    errors: i.numErrors, warnings: i.numWarnings, infos: i.numInfos, hints: i.numHints,
    messages: i.messages.slice(0, 5).map((m) => `${m.code} ${m.pointer}: ${m.message}`),
  }));
}).catch((e) => { console.error(String(e)); process.exit(2); });
