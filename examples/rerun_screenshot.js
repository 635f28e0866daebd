const { chromium } = require('playwright-core');
(async () => {
  const b = await chromium.launch({ executablePath: '/usr/bin/chromium', args: ['--no-sandbox','--enable-unsafe-swiftshader','--use-angle=swiftshader','--ignore-gpu-blocklist','--enable-webgl'] });
  const p = await b.newPage({ viewport: { width: 1600, height: 900 } });
  p.on('console', m => { if (m.type()==='error') console.log('console:', m.text().slice(0,200)); });
  await p.goto(process.argv[2]);
  await p.waitForTimeout(parseInt(process.argv[4]||'45000'));
  await p.screenshot({ path: process.argv[3] });
  await b.close();
})();
