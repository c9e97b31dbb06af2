// The chart library (uPlot from npm, served by the server at /vendor/uplot/): the one place
// that names its URL, so panels import it from core like everything else.

export { default } from "/vendor/uplot/uPlot.esm.js";
