// node --test cloud/web/tests/ : the dashboard's pure modules (no DOM).
import { test } from "node:test";
import assert from "node:assert/strict";

import { TimeRing, ringFromSeries } from "../ring.js";
import { decimate } from "../decimate.js";
import { fitTrack, pathData, joinFixes, metresBetween } from "../project.js";
import { valueTicks, paddedRange, timeTicks } from "../axes.js";
import { fixed, relativeTime, bytes, duration, nsParam, MISSING } from "../format.js";

test("ring keeps its capacity and drops the oldest", () => {
  const r = new TimeRing(4);
  for (let i = 0; i < 10; i += 1) r.push(i, i * 10);
  assert.equal(r.size, 4);
  assert.equal(r.firstT, 6);
  assert.equal(r.lastT, 9);
  assert.equal(r.valueAt(7.5), 70);
  assert.ok(Number.isNaN(r.valueAt(5)));
});

test("ring ignores old points, coalesces close ones, trims by time", () => {
  const r = new TimeRing(100, 10);
  assert.ok(r.push(0, 1));
  assert.ok(!r.push(0, 2));
  assert.ok(r.push(5, -3)); // merged into the point at 0
  assert.equal(r.size, 1);
  assert.equal(r.lo[r.index(0)], -3);
  assert.equal(r.hi[r.index(0)], 1);
  assert.equal(r.v[r.index(0)], -3);
  r.push(20, 4);
  r.push(40, 5);
  r.trimBefore(20);
  assert.equal(r.size, 2);
  assert.equal(r.firstT, 20);
  assert.ok(!r.push(NaN, 1));
  assert.ok(!r.push(50, NaN));
});

test("an hour at 10 Hz in a 30-minute ring stays bounded", () => {
  const windowMs = 30 * 60000;
  const r = new TimeRing(24000, windowMs / 20000);
  for (let i = 0; i < 36000; i += 1) {
    r.push(i * 100, Math.sin(i / 100));
    r.trimBefore(i * 100 - windowMs);
  }
  assert.ok(r.size <= 20001, `size ${r.size}`);
  assert.ok(r.lastT - r.firstT <= windowMs);
});

test("ring from a bucketed series keeps min and max", () => {
  const r = ringFromSeries({ t_ns: [1e6, 2e6], values: [1, 2], min: [0, 1], max: [3, 4],
    bucketed: true }, 10, 0, 2);
  assert.equal(r.size, 2);
  assert.equal(r.lo[r.index(1)], 2);
  assert.equal(r.hi[r.index(1)], 8);
  assert.equal(r.firstT, 1);
  assert.equal(ringFromSeries(null, 5).size, 0);
});

test("decimation gives at most one column per pixel and keeps the peaks", () => {
  const r = new TimeRing(20000);
  for (let i = 0; i < 18000; i += 1) r.push(i * 100, i === 9001 ? 1000 : Math.sin(i));
  const { cols, min, max } = decimate(r, 0, 18000 * 100, 600);
  assert.ok(cols.length <= 600);
  assert.equal(cols.length, 600);
  assert.equal(max, 1000);
  assert.ok(min < -0.99);
  assert.ok(cols.some((c) => c.max === 1000));
  for (let i = 1; i < cols.length; i += 1) assert.ok(cols[i].x > cols[i - 1].x);
  assert.equal(decimate(r, 5, 5, 100).cols.length, 0);
  assert.equal(decimate(new TimeRing(2), 0, 1, 100).cols.length, 0);
});

test("decimation honours the window bounds", () => {
  const r = new TimeRing(100);
  for (let i = 0; i < 100; i += 1) r.push(i, i);
  const { cols, min, max } = decimate(r, 10, 19, 10);
  assert.equal(min, 10);
  assert.equal(max, 19);
  assert.equal(cols.length, 10);
  assert.equal(cols[9].x, 9);
});

test("the track is fitted into the box, north up", () => {
  const lats = [45.0, 45.001, 45.0];
  const lons = [126.0, 126.0, 126.002];
  const { points, toXY } = fitTrack(lats, lons, 400, 300, 10);
  assert.equal(points.length, 3);
  for (const [x, y] of points) {
    assert.ok(x >= 9.99 && x <= 390.01, `x ${x}`);
    assert.ok(y >= 9.99 && y <= 290.01, `y ${y}`);
  }
  assert.ok(points[1][1] < points[0][1], "north is up");
  assert.ok(points[2][0] > points[0][0], "east is right");
  // east-west 0.002 deg at 45 deg is ~157 m, north-south 0.001 deg ~111 m: width-bound
  assert.ok(Math.abs(points[2][0] - points[0][0] - 380) < 1e-6);
  const [x, y] = toXY(45.0005, 126.001);
  assert.ok(x > 10 && x < 390 && y > 10 && y < 290);
});

test("unusable fixes are left out, a single point is centred", () => {
  const { points } = fitTrack([NaN, 0, 45], [1, 0, 126], 200, 100, 5);
  assert.equal(points.length, 1);
  assert.deepEqual(points[0].map(Math.round), [100, 50]);
  assert.equal(fitTrack([], [], 200, 100).points.length, 0);
  assert.equal(pathData([]), "");
  assert.equal(pathData([[1, 2], [3.14159, 4]]), "M1 2L3.1 4");
});

test("fixes are joined on time", () => {
  const j = joinFixes({ t_ns: [1e6, 2e6, 3e6], values: [1, 2, 3] },
    { t_ns: [1e6, 3e6], values: [10, 30] });
  assert.deepEqual(j, { t: [1, 3], lat: [1, 3], lon: [10, 30] });
  assert.deepEqual(joinFixes(null, undefined), { t: [], lat: [], lon: [] });
  assert.ok(Math.abs(metresBetween(45, 126, 45.001, 126) - 111.32) < 0.01);
});

test("axis ticks are round", () => {
  const { ticks, decimals } = valueTicks(0, 1000, 5);
  assert.deepEqual(ticks, [0, 200, 400, 600, 800, 1000]);
  assert.equal(decimals, 0);
  assert.equal(valueTicks(0.1, 0.37, 4).decimals, 1);
  assert.equal(valueTicks(0, 1, 4).decimals, 2);
  assert.deepEqual(valueTicks(0, 1, 4).ticks, [0, 0.25, 0.5, 0.75, 1]);
  assert.deepEqual(paddedRange(5, 5), [4.75, 5.25]);
  assert.deepEqual(paddedRange(NaN, 1), [0, 1]);
  assert.equal(paddedRange(10, 20, true)[0], 0);
  const t = timeTicks(0, 600000, 50000);
  assert.equal(t.step, 60000);
  assert.ok(t.ticks.every((x) => x >= 0 && x <= 600000));
});

test("formatting", () => {
  assert.equal(fixed(11.234, 1), "11.2");
  assert.equal(fixed(-0.01, 1), "0.0");
  assert.equal(fixed(undefined, 1), MISSING);
  assert.equal(fixed("3", 1), MISSING);
  assert.equal(relativeTime(1000, 1500), "just now");
  assert.equal(relativeTime(0, 30000), "30 s ago");
  assert.equal(relativeTime(null, 0), "never");
  assert.equal(bytes(0), "0 B");
  assert.equal(bytes(1544144), "1.54 MB");
  assert.equal(duration(83.44), "1:23.4");
  assert.equal(duration(59.96), "1:00.0");
  assert.equal(duration(3725), "1:02:05");
  assert.equal(nsParam(1797620041247.1853, "from"), "1797620041247000000");
  assert.equal(nsParam(1797620041247.1853, "to"), "1797620041248999999");
});
