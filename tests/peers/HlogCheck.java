// Reads an HdrHistogram interval log with the Java reference implementation's
// HistogramLogReader (what HistogramLogAnalyzer uses) and prints, per tag,
// the number of intervals, the total count, the max and the p99 of all the
// tag's intervals added together:
//   TAG intervals=N count=N max=N p99=N
// Run: java -cp /usr/share/java/hdrhistogram.jar tests/peers/HlogCheck.java FILE.hlog
import org.HdrHistogram.EncodableHistogram;
import org.HdrHistogram.Histogram;
import org.HdrHistogram.HistogramLogReader;

import java.util.Map;
import java.util.TreeMap;

public class HlogCheck {
    public static void main(String[] args) throws Exception {
        HistogramLogReader reader = new HistogramLogReader(args[0]);
        Map<String, Histogram> sums = new TreeMap<>();
        Map<String, Integer> intervals = new TreeMap<>();
        EncodableHistogram e;
        while ((e = reader.nextIntervalHistogram()) != null) {
            Histogram h = (Histogram) e;
            String tag = h.getTag() == null ? "(untagged)" : h.getTag();
            Histogram sum = sums.get(tag);
            if (sum == null) {
                sum = new Histogram(h.getLowestDiscernibleValue(), h.getHighestTrackableValue(), h.getNumberOfSignificantValueDigits());
                sums.put(tag, sum);
            }
            sum.add(h);
            intervals.merge(tag, 1, Integer::sum);
        }
        System.out.println("StartTime " + reader.getStartTimeSec());
        for (Map.Entry<String, Histogram> s : sums.entrySet()) {
            Histogram h = s.getValue();
            System.out.println(s.getKey() + " intervals=" + intervals.get(s.getKey()) + " count=" + h.getTotalCount()
                + " max=" + h.getMaxValue() + " p99=" + h.getValueAtPercentile(99.0));
        }
    }
}
